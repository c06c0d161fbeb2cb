"""Leaderboard throughput: episodes per minute per embodiment and agent, serial against a
process pool and one episode at a time against lockstep batches, measured in the same run,
and what that makes of the profiles.

For each agent and embodiment, the same ``--episodes`` seeded episodes of ``--task`` run in
four ways, each into a fresh folder (nothing is resumed): one worker in this process; the
pool of ``--workers``; and each of those again with ``--batch-envs`` episodes per worker in
lockstep (one batched policy call per step; ``replay`` does not batch). Episode cost depends
on the policy: a failing episode runs to the task's time limit, a successful one stops
early, so rates differ by agent as much as by embodiment; a batch runs as long as its
longest episode, so it gains most when its episodes end together. Batched episodes are other
episodes (they depend on their batch-mates), so their successes are shown too. A pool's rate
includes starting its workers (imports, checkpoint, envs: seconds, which a short run of cheap
episodes feels); ``worker s/ep`` is the workers' own seconds per episode from the records
(a batch's shared out over its episodes), unbatched against batched, without that. The profile
estimate sums, over every task and the measured agents and embodiments (all 16 pairs and
both baselines by default; fewer with ``--embodiments`` or ``--agents``), the episodes of the
profile divided by the measured rate of that embodiment and agent (this task's rate standing
in for every task's).

    python benchmarks/leaderboard_speed.py [--task PegInHole] [--episodes 8] [--workers 2]
        [--batch-envs 4] [--agents dp,eadp] [--embodiments Oracle,UR10e,UAM,UAMDisturbed]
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

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="PegInHole", choices=list(registry.TASKS))
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--batch-envs", type=int, default=4)
    p.add_argument("--agents", default="dp,eadp")
    p.add_argument("--embodiments", default=",".join(registry.EMBODIMENTS))
    p.add_argument("--seed", type=int, default=1000)
    a = p.parse_args()
    import torch

    torch.set_num_threads(1)
    specs = {"dp": ("dp", {}), "eadp": ("eadp", {"guidance_scale": LEADERBOARD_LAMBDA}), "replay": ("replay", {})}
    W, B = a.workers, a.batch_envs
    ways = [(1, 1), (W, 1), (1, B), (W, B)]
    names = ["serial", f"x{W}", f"batch {B}", f"x{W} b{B}"]
    rates = _measure(a, specs, ways, names, W, B)
    n_tasks = len(registry.TASKS)
    for prof, cfg in PROFILES.items():
        est = {k: sum(n_tasks * cfg["episodes"] / r[k] for r in rates.values()) for k in ((W, 1), (W, B))}
        print(f"profile {prof} ({cfg['episodes']} episodes x {n_tasks} tasks x {len(rates)} agent-"
              f"embodiment pairs) at these rates, {W} workers: {est[(W, 1)]:.0f} min one episode at a time, "
              f"{est[(W, B)]:.0f} min in batches of {B}")


def _measure(a, specs, ways, names, W, B) -> dict[tuple[str, str], dict[tuple[int, int], float]]:
    from umiable_bench.leaderboard.evaluate import evaluate, plan_jobs

    rates: dict[tuple[str, str], dict[tuple[int, int], float]] = {}
    print(f"{a.task}, {a.episodes} episodes each (seeds {a.seed}-{a.seed + a.episodes - 1}), "
          f"{os.cpu_count()} cores; episodes per minute (successes):")
    print(f"{'agent':6s} {'embodiment':13s} " + " ".join(f"{n:>14s}" for n in names)
          + f" {'pool/serial':>11s} {'batched/pool':>12s} {'worker s/ep b1 / b' + str(B):>18s}")
    with tempfile.TemporaryDirectory() as tmp:
        for name in a.agents.split(","):
            for emb in a.embodiments.split(","):
                jobs = plan_jobs([specs[name]], [a.task], [emb], a.episodes, a.seed)
                out = []
                for i, (w, b) in enumerate(ways):
                    # a folder per way, even where two ways are alike (--workers or --batch-envs
                    # 1): each runs afresh, never resumes the other's records
                    t0 = time.perf_counter()
                    recs = evaluate(jobs, Path(tmp) / f"{name}-{emb}-{i}", workers=w, batch_envs=b, progress=False)
                    out.append((len(recs) / ((time.perf_counter() - t0) / 60), sum(bool(r["success"]) for r in recs),
                                sum(r["wall_time"] for r in recs) / len(recs)))
                rates[(name, emb)] = {k: v[0] for k, v in zip(ways, out)}
                cells = " ".join(f"{v[0]:8.1f} ({v[1]:>2d})" for v in out)
                serial, pool, batched, pool_batched = out
                print(f"{name:6s} {emb:13s} {cells} {pool[0] / serial[0]:10.2f}x "
                      f"{pool_batched[0] / pool[0]:11.2f}x {serial[2]:7.2f} / {batched[2]:.2f}"
                      f" ({serial[2] / batched[2]:.2f}x)", flush=True)
    return rates


if __name__ == "__main__":
    main()
