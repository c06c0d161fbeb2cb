"""Validation runs: where recipes, demonstration styles and guidance settings are chosen.

A choice made on the seeds a table reports on is not a result, so every choice is made here,
on the validation seeds :data:`VALIDATION_SEEDS` (2000-2099), never on the leaderboard's test
seeds (1000 on): this module refuses any seed outside the validation range. By default it
runs DP with a checkpoint on the Oracle (which saturates near 100%: the keep-or-retrain bar,
:data:`KEEP_AT`) and on :mod:`LaggyOracle <umiable_bench.embodiments.validation>`, an
imprecise robot that is none of the test embodiments::

    python -m umiable_bench.leaderboard.validate --task PegInHole --checkpoint runs/PegInHole/policy.pt
    python -m umiable_bench.leaderboard.validate --task PegInHole --agent dp,eadp --embodiment UAMDisturbed \\
        --episodes 40          # a guidance choice, on the embodiment it guides

It prints successes, the rate and its 95% Wilson interval per (agent, embodiment), writes them
to ``OUT/validation.json`` beside ``OUT/episodes.jsonl`` (resumable, as every evaluation),
and says whether the checkpoint clears :data:`KEEP_AT` on the Oracle. Blocks of 20 seeds swing
by 30 points: compare recipes on 40 or more episodes each.

The agent and resume options are ``umiable evaluate``'s, checked by the same code
(:func:`~umiable_bench.cli_parser.agent_specs`, the same argument types, the same preflight):
``--guidance-scale``, ``--gradient``, ``--guidance-mode``, ``--guided-steps`` and
``--checkpoint`` for dp/eadp/eadp_refine, ``--agent-param`` for the other agents, ``--fresh``,
``--allow-mixed``; what does not fit is one line, before any episode. An ``--out`` whose
``episodes.jsonl`` holds a seed outside the validation range is refused (:func:`check_out`).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

VALIDATION_SEEDS = range(2000, 2100)
KEEP_AT = 0.95  # a checkpoint is kept at this Oracle success rate on validation seeds (paper: 98%)
DEFAULT_EMBODIMENTS = ("Oracle", "LaggyOracle")


def check_seeds(seed: int, episodes: int) -> None:
    """A ``ValueError`` unless seeds ``seed .. seed + episodes - 1`` are all validation seeds."""
    lo, hi = VALIDATION_SEEDS.start, VALIDATION_SEEDS.stop - 1
    last = seed + episodes - 1
    if seed < lo or last > hi:
        raise ValueError(f"seeds {seed}..{last} are not all validation seeds ({lo}..{hi}); choices are made "
                         "on those only (the leaderboard's test seeds start at 1000)")


def summarise(records: list[dict]) -> list[dict]:
    """One row per (agent label, task, embodiment): successes, episodes, rate, Wilson 95%."""
    from umiable_bench.leaderboard.report import agent_label
    from umiable_bench.metrics import wilson_interval

    groups: dict[tuple, list[dict]] = {}
    for r in records:
        groups.setdefault((agent_label(r), r["task"], r["embodiment"]), []).append(r)
    rows = []
    for (agent, task, emb), rs in groups.items():
        scored = [r for r in rs if r.get("success") is not None]
        k, n = sum(bool(r["success"]) for r in scored), len(scored)
        lo, hi = wilson_interval(k, n) if n else (float("nan"), float("nan"))
        rows.append({"agent": agent, "task": task, "embodiment": emb, "successes": k, "episodes": n,
                     "errors": len(rs) - n, "rate": k / n if n else float("nan"), "wilson95": [lo, hi],
                     "seeds": [min(r["seed"] for r in rs), max(r["seed"] for r in rs)]})
    return rows


def check_out(out: Path) -> None:
    """A ``ValueError`` naming ``out`` if its results file holds a record of a seed outside
    :data:`VALIDATION_SEEDS` (the leaderboard's test seeds 1000-1029, say): validation episodes
    are never appended beside test results (a line that is not a record is the file's own
    :class:`~umiable_bench.leaderboard.records.EpisodesFileError`, also a ``ValueError``)."""
    from umiable_bench.leaderboard.records import EPISODES_FILE, _scan

    path = Path(out) / EPISODES_FILE
    if not path.is_file():
        return
    seeds = sorted({r["seed"] for _, r in _scan(path)[0] if r["seed"] not in VALIDATION_SEEDS})
    if seeds:
        lo, hi = VALIDATION_SEEDS.start, VALIDATION_SEEDS.stop - 1
        some = ", ".join(map(str, seeds[:5])) + (f" and {len(seeds) - 5} more" if len(seeds) > 5 else "")
        raise ValueError(f"--out {out} holds results of seeds outside validation's {lo}..{hi} ({some} in "
                         f"{path}): validation episodes are not added to them; choose another --out")


PROG = "python -m umiable_bench.leaderboard.validate"


def build_parser() -> argparse.ArgumentParser:
    """``umiable evaluate``'s agent options (:func:`~umiable_bench.cli_parser.agent_specs`
    checks them alike) and resume options, on validation seeds and embodiments."""
    from umiable_bench import agent as agent_mod
    from umiable_bench import registry
    from umiable_bench.cli_parser import _agent_flags, _names, _positive_int, _resume_flags

    ap = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", required=True, choices=list(registry.TASKS))
    _agent_flags(ap, agent_mod.agent_names(), several=True)
    ap.add_argument("--embodiment", type=_names("embodiment", list(registry.EMBODIMENTS)),
                    default=list(DEFAULT_EMBODIMENTS),
                    help=f"comma-separated (default {','.join(DEFAULT_EMBODIMENTS)})")
    ap.add_argument("--episodes", type=_positive_int, default=50, help="per agent and embodiment (default 50)")
    ap.add_argument("--seed", type=int, default=VALIDATION_SEEDS.start, help="first seed (default 2000)")
    ap.add_argument("--workers", type=_positive_int, default=2, help="worker processes (default 2)")
    ap.add_argument("--out", type=Path, default=None, help="default outputs/validate-TASK")
    _resume_flags(ap)
    return ap


def main(argv: list[str] | None = None) -> int:
    import umiable_bench  # noqa: F401  (registers the built-ins)
    import umiable_bench.embodiments.validation  # noqa: F401  (registers LaggyOracle)
    from umiable_bench.cli import _run_jobs
    from umiable_bench.cli_parser import agent_specs
    from umiable_bench.leaderboard.evaluate import plan_jobs

    args = build_parser().parse_args(argv)
    args.command = "validate"
    out = args.out or Path("outputs") / f"validate-{args.task}"
    try:
        check_seeds(args.seed, args.episodes)
        agents = agent_specs(argparse.Namespace(**{**vars(args), "task": [args.task]}))
        jobs = plan_jobs(agents, [args.task], args.embodiment, args.episodes, args.seed)
        check_out(out)
    except ValueError as e:
        print(f"validate: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    records = _run_jobs(args, jobs, out, prog="validate")
    if isinstance(records, int):
        return records
    rows = summarise(records)
    try:
        (out / "validation.json").write_text(json.dumps({"checkpoint": str(args.checkpoint or "shipped"),
                                                          "rows": rows}, indent=1) + "\n")
    except OSError as e:
        print(f"validate: error: the episodes are kept, but validation.json could not be written: {e}",
              file=sys.stderr)
        return 2
    print(f"{'agent':<28} {'embodiment':<14} {'successes':>10} {'rate':>6}  wilson95")
    for r in rows:
        errors = f"  ({r['errors']} error{'s' * (r['errors'] != 1)})" if r["errors"] else ""
        print(f"{r['agent']:<28} {r['embodiment']:<14} {r['successes']:>4}/{r['episodes']:<5} {r['rate']:>6.2f}  "
              f"[{r['wilson95'][0]:.2f}, {r['wilson95'][1]:.2f}]{errors}")
    oracle = [r for r in rows if r["embodiment"] == "Oracle" and r["agent"] == "dp"]
    if oracle:
        r = oracle[0]
        verdict = "kept" if r["rate"] >= KEEP_AT else "not kept"
        print(f"Oracle DP {r['rate']:.0%} against the {KEEP_AT:.0%} bar: {verdict}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
