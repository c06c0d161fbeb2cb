"""Holding still under each anchor: how far every robot drifts while every action says "hold
where you are", beside its error to a world-fixed target.

For each embodiment, anchor and task: ``--seeds`` seeded starts (validation seeds from 2000),
8 s of identity waypoints (:func:`~umiable_bench.leaderboard.tracking_profile.hold_still`):
the tcp's largest distance from its start pose, and over the same 8 s with the start pose as
the world-fixed target, the tcp's mean distance from it. Under the measured anchor a robot
that lags drifts (each chunk restarts from where it lagged to); under the commanded anchor
its drift should be no more than its error to a still target::

    python benchmarks/hold_still.py [--embodiments Oracle,UR10e,UAM,UAMDisturbed,LaggyOracle]
        [--tasks PegInHole,RotateValve] [--seeds 3]
"""
from __future__ import annotations

import argparse

import numpy as np


def main(argv: list[str] | None = None) -> int:
    import umiable_bench  # noqa: F401
    import umiable_bench.embodiments.validation  # noqa: F401  (registers LaggyOracle)
    from umiable_bench.env import UmiEnv
    from umiable_bench.leaderboard.tracking_profile import hold_still
    from umiable_bench.leaderboard.validate import VALIDATION_SEEDS

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--embodiments", default="Oracle,UR10e,UAM,UAMDisturbed,LaggyOracle")
    ap.add_argument("--tasks", default="PegInHole,RotateValve")
    ap.add_argument("--seeds", type=int, default=3)
    a = ap.parse_args(argv)
    seeds = range(VALIDATION_SEEDS.start, VALIDATION_SEEDS.start + a.seeds)
    print(f"8 s of 'hold where you are', seeds {seeds.start}-{seeds.stop - 1}: the tcp's largest drift from its start "
          "(mm) and, beside it, its mean error to the start pose as a world-fixed target (mm); min-max over seeds")
    print(f"{'embodiment':<13} {'task':<12} {'measured: drift':>16} {'fixed':>12} {'commanded: drift':>17} "
          f"{'fixed':>12}")
    for emb in a.embodiments.split(","):
        for task in a.tasks.split(","):
            cells = []
            for anchor in ("measured", "commanded"):
                h = [hold_still(UmiEnv(task, emb, anchor=anchor), s) for s in seeds]
                drift = np.array([x["drift_max_mm"] for x in h])
                fixed = np.array([x["fixed_mean_mm"] for x in h])
                cells += [f"{drift.min():.1f}-{drift.max():.1f}", f"{fixed.min():.1f}-{fixed.max():.1f}"]
            print(f"{emb:<13} {task:<12} {cells[0]:>16} {cells[1]:>12} {cells[2]:>17} {cells[3]:>12}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
