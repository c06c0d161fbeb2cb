"""CI regression of success rates: a fixed seeded subset of the leaderboard against a
committed reference that this module writes.

The subset (:data:`SUBSET`): PegInHole and PickAndPlace, on the Oracle and on UAMDisturbed,
DP and EADP (lambda 1.5), :data:`EPISODES` seeds each from :data:`SEED` (held out from the
demonstrations). ``python -m umiable_bench.leaderboard.regression --write`` evaluates it and
writes :data:`REFERENCE` (success counts per group, the records' code version, the command);
never edit that file by hand. :func:`check` evaluates the subset again and returns the groups
whose success count fell below the reference by more than the binomial tolerance: a
one-sided 95% bound on a binomial count at the reference rate, plus one episode
(``k_ref - k_now > 1.645 sqrt(n p (1 - p)) + 1``), so a flipped episode from floating-point
differences between machines passes and a real loss of success does not.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

REFERENCE = Path(__file__).resolve().parent / "regression_reference.json"
TASKS = ("PegInHole", "PickAndPlace")
EMBODIMENTS = ("Oracle", "UAMDisturbed")
EPISODES = 4  # per group: 32 episodes, about 2 min on 2 workers here
SEED = 1000
LAMBDA = 1.5
Z_ONE_SIDED_95 = 1.6448536269514722


def subset_jobs(episodes: int = EPISODES, seed: int = SEED):
    from umiable_bench.leaderboard.evaluate import plan_jobs

    return plan_jobs(["dp", ("eadp", {"guidance_scale": LAMBDA})], TASKS, EMBODIMENTS, episodes, seed)


def counts(records: list[dict]) -> dict[str, dict[str, int]]:
    """``{"agent|task|embodiment": {"episodes": n, "successes": k, "errors": e}}``."""
    from umiable_bench.leaderboard.report import agent_label

    out: dict[str, dict[str, int]] = {}
    for r in records:
        c = out.setdefault(f"{agent_label(r)}|{r['task']}|{r['embodiment']}",
                           {"episodes": 0, "successes": 0, "errors": 0})
        if r.get("success") is None:
            c["errors"] += 1
        else:
            c["episodes"] += 1
            c["successes"] += int(bool(r["success"]))
    return dict(sorted(out.items()))


def tolerance(k_ref: int, n: int) -> float:
    """How many successes fewer than the reference's still pass."""
    p = k_ref / n if n else 0.0
    return Z_ONE_SIDED_95 * math.sqrt(n * p * (1 - p)) + 1.0


def compare(reference: dict[str, dict[str, int]], now: dict[str, dict[str, int]]) -> list[str]:
    """Why each group fails (a missing group, an error row, a drop past tolerance); [] if none."""
    bad = []
    for key, ref in reference.items():
        cur = now.get(key)
        if cur is None:
            bad.append(f"{key}: not evaluated")
            continue
        if cur["errors"]:
            bad.append(f"{key}: {cur['errors']} episode(s) could not be run (error rows)")
        if cur["episodes"] != ref["episodes"]:
            bad.append(f"{key}: {cur['episodes']} episodes, the reference has {ref['episodes']}")
            continue
        drop = ref["successes"] - cur["successes"]
        if drop > tolerance(ref["successes"], ref["episodes"]):
            bad.append(f"{key}: {cur['successes']}/{cur['episodes']} successes, the reference "
                       f"{ref['successes']}/{ref['episodes']} (tolerance {tolerance(ref['successes'], ref['episodes']):.2f})")
    return bad


def evaluate_subset(out_dir: Path, workers: int = 2) -> list[dict]:
    from umiable_bench.leaderboard.evaluate import evaluate

    return evaluate(subset_jobs(), out_dir, workers=workers, progress=False)


def load_reference(path: Path = REFERENCE) -> dict:
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"no regression reference at {path}: make one with "
                                "python -m umiable_bench.leaderboard.regression --write") from None


def check(out_dir: Path, workers: int = 2, path: Path = REFERENCE) -> list[str]:
    ref = load_reference(path)
    return compare(ref["counts"], counts(evaluate_subset(out_dir, workers)))


def main(argv: list[str] | None = None) -> int:
    import tempfile

    from umiable_bench.provenance import code_version

    p = argparse.ArgumentParser(prog="python -m umiable_bench.leaderboard.regression", description=__doc__)
    p.add_argument("--write", action="store_true", help=f"evaluate the subset and write {REFERENCE.name}")
    p.add_argument("--workers", type=int, default=2)
    a = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        recs = evaluate_subset(Path(tmp), a.workers)
    now = counts(recs)
    if a.write:
        REFERENCE.write_text(json.dumps({
            "command": "python -m umiable_bench.leaderboard.regression --write",
            "code_version": dict(code_version()), "episodes": EPISODES, "seed": SEED, "lambda": LAMBDA,
            "counts": now}, indent=1, sort_keys=True) + "\n")
        print(f"wrote {REFERENCE}")
    else:
        bad = compare(load_reference()["counts"], now)
        print("\n".join(bad) if bad else "every group within tolerance")
        if bad:
            return 1
    for k, c in now.items():
        print(f"{k}: {c['successes']}/{c['episodes']}" + (f" ({c['errors']} errors)" if c["errors"] else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
