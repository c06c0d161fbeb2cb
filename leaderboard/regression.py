"""CI regression of success rates: a fixed seeded subset of the leaderboard against a
committed reference that this module writes.

**The subset** (:data:`PAIRS`): seeds from :data:`SEED`, each group (agent, task,
embodiment) with as many episodes as its rate needs for the power below, within about 5
minutes on 2 workers here: DP and EADP (lambda 1.5) on PegInHole on the Oracle (20 each) and
on the UR10e (30 each: its 30/30 needs more episodes than a lower rate to see a drop past
another CPU's flips), and DP on PickAndPlace on the UAM (40: 80% in the published run, whose
rate under the UAM's flip bound needs 40 episodes for the power: at 20 it fell below 0.8 as
the model change lifted the rate). Measured on a slow day, 2 workers: the Oracle's episodes
took 1.9-2.4 s each, the UR10e's 1.5-2.5 s, the UAM's 15 s (EADP's 20 s) with the code of
then; the published table's DP episodes on PickAndPlace-UAM took 1.0 s each (4.3 s at most).
UAMDisturbed is left out: under the measured anchor none of its DP groups reaches the 30% a
30-point drop needs to be possible at all (its best are 27% in the published run).

``python -m umiable_bench.leaderboard.regression --write`` evaluates the subset and writes
:data:`REFERENCE` (success counts per group, the code version, the command); it refuses to
write from a dirty tree unless ``--allow-dirty`` (the reference must say which commit made it);
never edit that file by hand. :func:`check` evaluates the subset again and returns the
groups whose success count fell by :func:`threshold` or more.

**The threshold: what another CPU may change.** An episode is a function of its seed on one
machine and library build, so on the machine that wrote the reference the counts come back
exactly. On another CPU rounding differs (FMA, BLAS kernels) and a closed loop can amplify it
until an episode ends the other way. Measured: of 160 episodes (``make leaderboard``)
rerun on an AMD machine against records made on an Intel one, 4 flipped (3 of 40 on
UAMDisturbed, 1 of 40 on the UR10e, none on the Oracle); a rounding change below 1e-6 in
the sampled actions (lockstep batching) flipped 19 of 240 UAM episodes, 17 of 240
UAMDisturbed, 3 of 240 UR10e and 0 of 240 Oracle. :data:`FLIP` bounds the chance that one
episode flips, per embodiment, above all of those (0.10 on the UAMs against 0.071-0.079
measured; 0.05 on the UR10e against 0.013-0.025; 0.02 on the Oracle against 0). Each of the
group's ``k`` successes then fails with probability ``f`` and each of its ``n - k``
failures succeeds with it, so the drop ``D = Bin(k, f) - Bin(n - k, f)``; :func:`threshold`
is the smallest drop ``d`` with ``P(D >= d) <= ALPHA / groups`` (:data:`ALPHA` = 1% for the
whole subset, split evenly: Bonferroni), so a machine of another CPU fails CI with
probability at most 1% under that model.

**The power: what a real loss does.** A policy whose success rate fell by
:data:`DETECT_DROP` (30 points) from the reference's ``k / n`` succeeds ``Bin(n, k/n - 0.3)``
times; :func:`power` is the chance that this is at least ``d`` below ``k``. Every group of
the committed reference has power >= :data:`MIN_POWER` (80%): a test recomputes it from the
reference, so a reference with too few episodes for its rates fails and has to be resized,
and another test evaluates a deliberately worse agent (DP acting one step late) against it.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

REFERENCE = Path(__file__).resolve().parent / "regression_reference.json"
SEED = 1000
LAMBDA = 1.5
DP, EADP = "dp", ("eadp", {"guidance_scale": LAMBDA})
ALPHA = 0.01  # the chance that a machine of another CPU fails the whole subset (flip model)
DETECT_DROP = 0.30  # the loss of success rate the check must catch ...
MIN_POWER = 0.80  # ... with at least this probability, in every group
# a bound on the chance that an episode ends the other way on another CPU (module docstring)
FLIP = {"Oracle": 0.02, "UR10e": 0.05, "UAM": 0.10, "UAMDisturbed": 0.10}
COMMAND = "python -m umiable_bench.leaderboard.regression --write"


@dataclass(frozen=True)
class Pair:
    task: str
    embodiment: str
    episodes: int  # per agent
    agents: tuple = (DP, EADP)

    def labels(self) -> list[str]:
        """The report's labels of its agents (``dp``, ``eadp(guidance_scale=1.5)``)."""
        from umiable_bench.leaderboard.report import agent_label

        return [agent_label({"agent": a} if isinstance(a, str) else {"agent": a[0], "agent_params": a[1]})
                for a in self.agents]


PAIRS = (Pair("PegInHole", "Oracle", 20), Pair("PegInHole", "UR10e", 30), Pair("PickAndPlace", "UAM", 40, (DP,)))


def subset_jobs(seed: int = SEED, pairs: tuple[Pair, ...] = PAIRS):
    from umiable_bench.leaderboard.evaluate import plan_jobs

    return [j for p in pairs for j in plan_jobs(p.agents, [p.task], [p.embodiment], p.episodes, seed)]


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


def _binomial(n: int, p: float) -> list[float]:
    return [math.comb(n, i) * p ** i * (1 - p) ** (n - i) for i in range(n + 1)]


def drop_distribution(k: int, n: int, flip: float) -> dict[int, float]:
    """``P(D = d)`` for the drop ``D = Bin(k, flip) - Bin(n - k, flip)`` of a group's
    success count when each of its ``n`` episodes ends the other way with chance ``flip``."""
    lost, gained = _binomial(k, flip), _binomial(n - k, flip)
    out: dict[int, float] = {}
    for a, pa in enumerate(lost):
        for b, pb in enumerate(gained):
            out[a - b] = out.get(a - b, 0.0) + pa * pb
    return out


def threshold(k: int, n: int, flip: float, alpha: float) -> int:
    """The smallest drop ``d`` of the success count with ``P(D >= d) <= alpha`` under
    :func:`drop_distribution`: a group fails when it has ``d`` or more successes fewer than
    its reference's ``k``."""
    dist = drop_distribution(k, n, flip)
    tail = 1.0
    for d in range(-(n - k), n + 2):
        if tail <= alpha:
            return max(d, 1)
        tail -= dist.get(d, 0.0)
    return n + 1


def power(k: int, n: int, d: int, drop: float = DETECT_DROP) -> float:
    """The chance that a policy whose success rate is ``k / n - drop`` has ``d`` or more
    successes fewer than ``k`` in ``n`` episodes (0 if the rate cannot fall that far)."""
    p = k / n - drop
    if p < 0 or k - d < 0:
        return 0.0
    return sum(_binomial(n, p)[: k - d + 1])


def group_alpha(groups: int) -> float:
    return ALPHA / max(groups, 1)


def rules(reference: dict[str, dict[str, int]]) -> dict[str, dict[str, float]]:
    """Per reference group: its flip bound, threshold ``d`` and power against a 30-point drop."""
    a = group_alpha(len(reference))
    out = {}
    for key, ref in reference.items():
        emb = key.rsplit("|", 1)[-1]
        f = FLIP.get(emb, max(FLIP.values()))
        d = threshold(ref["successes"], ref["episodes"], f, a)
        out[key] = {"flip": f, "threshold": d, "power": power(ref["successes"], ref["episodes"], d)}
    return out


def compare(reference: dict[str, dict[str, int]], now: dict[str, dict[str, int]]) -> list[str]:
    """Why each group fails (a missing group, an error row, a drop of its threshold or more); [] if none."""
    bad = []
    rule = rules(reference)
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
        d = rule[key]["threshold"]
        if ref["successes"] - cur["successes"] >= d:
            bad.append(f"{key}: {cur['successes']}/{cur['episodes']} successes, the reference "
                       f"{ref['successes']}/{ref['episodes']} (fails at {d} or more fewer)")
    return bad


def evaluate_subset(out_dir: Path, workers: int = 2, pairs: tuple[Pair, ...] = PAIRS) -> list[dict]:
    from umiable_bench.leaderboard.evaluate import evaluate

    return evaluate(subset_jobs(pairs=pairs), out_dir, workers=workers, progress=False)


def load_reference(path: Path = REFERENCE) -> dict:
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"no regression reference at {path}: make one with {COMMAND}") from None


def check(out_dir: Path, workers: int = 2, path: Path = REFERENCE) -> list[str]:
    ref = load_reference(path)
    return compare(ref["counts"], counts(evaluate_subset(out_dir, workers)))


def main(argv: list[str] | None = None) -> int:
    import tempfile

    from umiable_bench.provenance import code_version

    p = argparse.ArgumentParser(prog="python -m umiable_bench.leaderboard.regression",
                                description="Evaluate CI's success-rate subset and check it against the committed "
                                            "reference (or write the reference, --write).")
    p.add_argument("--write", action="store_true", help=f"evaluate the subset and write {REFERENCE.name}")
    p.add_argument("--allow-dirty", action="store_true",
                   help="with --write: write even though tracked files differ from the commit (the reference "
                        "then names a commit that did not make it)")
    from umiable_bench.cli_parser import _positive_int

    p.add_argument("--workers", type=_positive_int, default=2, help="worker processes (default %(default)s)")
    a = p.parse_args(argv)
    version = dict(code_version())
    if a.write and version.get("git_dirty") and not a.allow_dirty:
        print(f"regression: error: tracked files differ from commit {version.get('git_commit')}: commit first, so "
              "that the reference names the code that made it (or pass --allow-dirty)", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        recs = evaluate_subset(Path(tmp), a.workers)
    now = counts(recs)
    if a.write:
        errors = [k for k, c in now.items() if c["errors"]]
        weak = [k for k, r in rules(now).items() if r["power"] < MIN_POWER]
        if errors or weak:
            print(f"regression: error: not written: {len(errors)} group(s) with error rows ({', '.join(errors)}); "
                  f"{len(weak)} below power {MIN_POWER} against a {DETECT_DROP:.0%} drop ({', '.join(weak)}): "
                  "resize PAIRS", file=sys.stderr)
            return 1
        REFERENCE.write_text(json.dumps({
            "command": COMMAND, "code_version": version, "seed": SEED, "lambda": LAMBDA,
            "pairs": [[x.task, x.embodiment, x.episodes, x.labels()] for x in PAIRS], "counts": now}, indent=1,
            sort_keys=True) + "\n")
        print(f"wrote {REFERENCE}")
        ref = now
    else:
        ref = load_reference()["counts"]
        bad = compare(ref, now)
        print("\n".join(bad) if bad else "every group above its threshold")
        if bad:
            return 1
    rule = rules(ref)
    for k, c in now.items():
        r = rule.get(k)
        extra = f" (fails at {r['threshold']} fewer than the reference; power {r['power']:.2f})" if r else ""
        print(f"{k}: {c['successes']}/{c['episodes']}" + (f" ({c['errors']} error{'s' * (c['errors'] != 1)})" if c["errors"] else "") + extra)
    return 0


if __name__ == "__main__":
    sys.exit(main())
