"""Leaderboard throughput: episodes per minute per embodiment and agent, serial against a
process pool, measured in the same run, and what that makes of the profiles.

For each agent and embodiment, the same ``--episodes`` seeded episodes of ``--task`` run once
with one worker (in this process) and once with ``--workers`` spawned workers (into fresh
folders, so nothing is resumed). Episode cost depends on the policy: a failing episode runs
to the task's time limit, a successful one stops early, so rates differ by agent as much as by
embodiment. The profile estimate sums, over the 16 pairs and the two baselines, the episodes
of the profile divided by the measured parallel rate of that embodiment and agent (this task's
rate standing in for every task's).

    python benchmarks/leaderboard_speed.py [--task PegInHole] [--episodes 4] [--workers 2]
        [--agents dp,eadp] [--embodiments Oracle,UR10e,UAM,UAMDisturbed]
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")


def main() -> None:
    from umiable_bench import registry
    from umiable_bench.cli import LEADERBOARD_LAMBDA, PROFILES
    from umiable_bench.leaderboard.evaluate import evaluate, plan_jobs

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="PegInHole", choices=list(registry.TASKS))
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--agents", default="dp,eadp")
    p.add_argument("--embodiments", default=",".join(registry.EMBODIMENTS))
    p.add_argument("--seed", type=int, default=1000)
    a = p.parse_args()
    import torch

    torch.set_num_threads(1)
    specs = {"dp": ("dp", {}), "eadp": ("eadp", {"guidance_scale": LEADERBOARD_LAMBDA}), "replay": ("replay", {})}
    rates: dict[tuple[str, str], float] = {}
    print(f"{a.task}, {a.episodes} episodes each (seeds {a.seed}-{a.seed + a.episodes - 1}), "
          f"{os.cpu_count()} cores; episodes per minute:")
    print(f"{'agent':8s} {'embodiment':13s} {'serial':>8s} {'x' + str(a.workers) + ' workers':>11s} {'speed-up':>9s}"
          f" {'successes':>9s}")
    with tempfile.TemporaryDirectory() as tmp:
        for name in a.agents.split(","):
            for emb in a.embodiments.split(","):
                jobs = plan_jobs([specs[name]], [a.task], [emb], a.episodes, a.seed)
                out = {}
                for w in (1, a.workers):
                    t0 = time.perf_counter()
                    recs = evaluate(jobs, Path(tmp) / f"{name}-{emb}-{w}", workers=w, progress=False)
                    out[w] = (len(recs) / ((time.perf_counter() - t0) / 60), sum(bool(r["success"]) for r in recs))
                rates[(name, emb)] = out[a.workers][0]
                print(f"{name:8s} {emb:13s} {out[1][0]:8.1f} {out[a.workers][0]:11.1f} "
                      f"{out[a.workers][0] / out[1][0]:8.2f}x {out[1][1]:>5d}/{a.episodes}")
    n_tasks = len(registry.TASKS)
    for prof, cfg in PROFILES.items():
        minutes = sum(n_tasks * cfg["episodes"] / r for r in rates.values())
        print(f"profile {prof} ({cfg['episodes']} episodes x {n_tasks} tasks x {len(rates)} agent-embodiment "
              f"pairs) at these rates: {minutes:.0f} min with {a.workers} workers")


if __name__ == "__main__":
    main()
