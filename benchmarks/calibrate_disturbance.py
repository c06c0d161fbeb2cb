"""Hover error of UAMDisturbed: the calibration behind its force range.

For each task the UAM hovers at its start pose (the reference re-anchored to the same world
pose every step) for ``--seconds`` of simulated time per seed; the mean tcp position error
after a 1.6 s settle is printed per task and over all. The paper's hardware figure, which the
disturbance is calibrated to, is about 3 cm.

    python benchmarks/calibrate_disturbance.py [--force 36] [--seconds 40] [--seeds 2]
"""
from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np

import umiable_bench  # noqa: F401
from umiable_bench import geometry as geo

TASKS = ("PegInHole", "RotateValve", "PickAndPlace", "OpenAndRetrieve")


def hover_error(task: str, force: float | None, seconds: float, seeds: int) -> float:
    env = gym.make(f"umiable/{task}-UAMDisturbed-v0")
    u = env.unwrapped
    if force is not None:
        u.embodiment.force_range[task] = force
    errs = []
    for seed in range(seeds):
        env.reset(seed=seed)
        T0 = u.embodiment.ee_pose(u.data)
        a = np.zeros((16, 10))
        a[:, 9] = u.gripper.width(u.data)
        for k in range(int(seconds / 0.8)):
            a[:, :9] = geo.pose_to_vec9(geo.relative_pose(u.embodiment.ee_pose(u.data), T0))
            _, _, term, trunc, info = env.step(a)
            if term or trunc:
                break
            if k >= 2:
                errs.append(np.linalg.norm(u.embodiment.ee_pose(u.data)[:3, 3] - T0[:3, 3]))
    env.close()
    return float(np.mean(errs))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--force", type=float, default=None, help="override the range (N) for every task")
    p.add_argument("--seconds", type=float, default=40.0)
    p.add_argument("--seeds", type=int, default=2)
    args = p.parse_args()
    out = {}
    for t in TASKS:
        out[t] = hover_error(t, args.force, args.seconds, args.seeds)
        print(f"{t:<16} mean hover tcp error {100 * out[t]:.2f} cm")
    print(f"{'all tasks':<16} mean hover tcp error {100 * np.mean(list(out.values())):.2f} cm")


if __name__ == "__main__":
    main()
