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


def main(argv: list[str] | None = None) -> int:
    import umiable_bench  # noqa: F401  (registers the built-ins)
    import umiable_bench.embodiments.validation  # noqa: F401  (registers LaggyOracle)
    from umiable_bench.leaderboard.evaluate import evaluate, plan_jobs

    ap = argparse.ArgumentParser(prog="python -m umiable_bench.leaderboard.validate",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", required=True)
    ap.add_argument("--checkpoint", type=Path, default=None, help="DP weights (default: the shipped ones)")
    ap.add_argument("--agent", default="dp", help="comma-separated: dp, eadp, eadp_refine (default dp)")
    ap.add_argument("--guidance-scale", type=float, default=1.5, help="lambda of the guided agents (default 1.5)")
    ap.add_argument("--agent-param", action="append", default=[], metavar="KEY=JSON",
                    help="another keyword argument of the guided agents (mode, guided_steps, clip, gradient)")
    ap.add_argument("--embodiment", default=",".join(DEFAULT_EMBODIMENTS),
                    help=f"comma-separated (default {','.join(DEFAULT_EMBODIMENTS)})")
    ap.add_argument("--episodes", type=int, default=50, help="per agent and embodiment (default 50)")
    ap.add_argument("--seed", type=int, default=VALIDATION_SEEDS.start, help="first seed (default 2000)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=None, help="default outputs/validate-TASK")
    args = ap.parse_args(argv)
    try:
        if args.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
        check_seeds(args.seed, args.episodes)
        if args.checkpoint is not None and not args.checkpoint.is_file():
            raise ValueError(f"--checkpoint {args.checkpoint} is not a file")
        extra = {}
        for item in args.agent_param:
            key, sep, value = item.partition("=")
            if not sep:
                raise ValueError(f"--agent-param {item!r}: expected KEY=JSON")
            try:
                extra[key] = json.loads(value)
            except json.JSONDecodeError:
                raise ValueError(f"--agent-param {item!r}: {value!r} is not JSON") from None
        ckpt = {"checkpoint": str(args.checkpoint)} if args.checkpoint is not None else {}
        agents = []
        for a in args.agent.split(","):
            if a == "dp":
                agents.append(("dp", ckpt))
            elif a in ("eadp", "eadp_refine"):
                agents.append((a, {"guidance_scale": args.guidance_scale, **extra, **ckpt}))
            else:
                raise ValueError(f"--agent {a!r} is not one of dp, eadp, eadp_refine")
        jobs = plan_jobs(agents, [args.task], args.embodiment.split(","), args.episodes, args.seed)
    except ValueError as e:
        print(f"validate: error: {e}", file=sys.stderr)
        return 2
    out = args.out or Path("outputs") / f"validate-{args.task}"
    records = evaluate(jobs, out, workers=args.workers)
    rows = summarise(records)
    (out / "validation.json").write_text(json.dumps({"checkpoint": str(args.checkpoint or "shipped"),
                                                      "rows": rows}, indent=1) + "\n")
    print(f"{'agent':<28} {'embodiment':<14} {'successes':>10} {'rate':>6}  wilson95")
    for r in rows:
        print(f"{r['agent']:<28} {r['embodiment']:<14} {r['successes']:>4}/{r['episodes']:<5} {r['rate']:>6.2f}  "
              f"[{r['wilson95'][0]:.2f}, {r['wilson95'][1]:.2f}]" + (f"  ({r['errors']} errors)" if r["errors"] else ""))
    oracle = [r for r in rows if r["embodiment"] == "Oracle" and r["agent"] == "dp"]
    if oracle:
        r = oracle[0]
        verdict = "kept" if r["rate"] >= KEEP_AT else "not kept"
        print(f"Oracle DP {r['rate']:.0%} against the {KEEP_AT:.0%} bar: {verdict}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
