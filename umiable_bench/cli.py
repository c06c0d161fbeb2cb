"""The ``umiable`` command: list, collect, replay, leaderboard."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _positive_int(s: str) -> int:
    try:
        v = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {s!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def _names(kind: str, known: list[str]):
    def parse(s: str) -> list[str]:
        names = [x for x in s.split(",") if x]
        for n in names:
            if n not in known:
                raise argparse.ArgumentTypeError(f"unknown {kind} {n!r}; known: {', '.join(known)}")
        return names
    return parse


def build_parser() -> argparse.ArgumentParser:
    from umiable_bench import registry

    tasks, embs = list(registry.TASKS), list(registry.EMBODIMENTS)
    p = argparse.ArgumentParser(prog="umiable", description="umiable-bench: how UMI-able is a robot?")
    sub = p.add_subparsers(dest="command", required=True)

    sub.add_parser("list", help="print every registered env id")

    c = sub.add_parser("collect", help="record scripted demonstrations as a zarr replay buffer")
    c.add_argument("--task", required=True, choices=tasks)
    c.add_argument("--episodes", type=_positive_int, default=200)
    c.add_argument("--out", type=Path, required=True, help="output .zarr directory (written atomically)")
    c.add_argument("--seed", type=int, default=0, help="first episode seed")
    c.add_argument("--obs-mode", choices=["state", "rgb"], default="state")

    r = sub.add_parser("replay", help="open-loop replay of the demonstrations on an embodiment")
    r.add_argument("--task", type=_names("task", tasks), default=tasks, help="comma-separated; default all")
    r.add_argument("--embodiment", type=_names("embodiment", embs), default=embs, help="comma-separated; default all")
    r.add_argument("--episodes", type=_positive_int, default=50)
    r.add_argument("--seed", type=int, default=0)

    lb = sub.add_parser("leaderboard", help="evaluate every registered pair, print and write the table")
    lb.add_argument("--episodes", type=_positive_int, default=30, help="episodes per task x embodiment (the paper: 30)")
    lb.add_argument("--workers", type=_positive_int, default=2)
    lb.add_argument("--out", type=Path, default=Path("leaderboard/results"))
    lb.add_argument("--task", type=_names("task", tasks), default=tasks)
    lb.add_argument("--embodiment", type=_names("embodiment", embs), default=embs)
    lb.add_argument("--seed", type=int, default=0)
    return p


def main(argv: list[str] | None = None) -> int:
    import umiable_bench  # noqa: F401  (registers everything)

    args = build_parser().parse_args(argv)
    if args.command == "list":
        from umiable_bench import registry

        print("\n".join(registry.env_ids()))
        return 0
    if args.command == "collect":
        from umiable_bench.collect import collect

        s = collect(args.task, args.episodes, args.out, seed=args.seed, obs_mode=args.obs_mode)
        print(f"{s['task']}: {s['successful']}/{s['attempted']} successful demonstrations -> {s['out']} "
              f"(strategies: {', '.join(s['strategies'])})")
        return 0
    if args.command == "replay":
        from umiable_bench.leaderboard.report import markdown, summarise
        from umiable_bench.replay import replay

        records = []
        for t in args.task:
            for e in args.embodiment:
                records += [{"agent": "replay", **r} for r in replay(t, e, range(args.seed, args.seed + args.episodes))]
        print(markdown(summarise(records)))
        return 0
    if args.command == "leaderboard":
        from umiable_bench.leaderboard.evaluate import evaluate, plan_jobs
        from umiable_bench.leaderboard.report import write_report

        jobs = plan_jobs(["replay"], args.task, args.embodiment, args.episodes, args.seed)
        records = evaluate(jobs, args.out, workers=args.workers)
        _, md = write_report(records, args.out)
        print(md)
        print(f"wrote {args.out / 'leaderboard.csv'}, {args.out / 'LEADERBOARD.md'}, "
              f"{args.out / 'success_rates.png'}")
        return 0
    return 2


if __name__ == "__main__":
    sys.exit(main())
