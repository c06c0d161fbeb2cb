"""Simulated seconds per wall-clock second for every registered id, beside raw mj_step.

A fixed action (hold the current pose, gripper as it is) is stepped for ``--steps`` env steps
(0.8 s of simulated time each) after a reset; the same compiled scene is then stepped with
bare ``mujoco.mj_step`` for the same simulated time. The ratio is how much of the budget the
controller, the reference interpolation and the observation take. Goals: Oracle ids > 50x,
UR10e > 30x, UAM > 10x real time on one core.

    python benchmarks/sim_speed.py [--steps 20] [--ids umiable/PegInHole-Oracle-v0,...]
"""
from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

import umiable_bench  # noqa: E402,F401
from umiable_bench import registry  # noqa: E402

GOALS = {"Oracle": 50.0, "UR10e": 30.0, "UAM": 10.0, "UAMDisturbed": 10.0}


def hold_action(width: float) -> np.ndarray:
    a = np.zeros((16, 10))
    a[:, 3] = a[:, 7] = 1.0
    a[:, 9] = width
    return a


def measure(env_id: str, steps: int) -> tuple[float, float]:
    env = gym.make(env_id)
    u = env.unwrapped
    env.reset(seed=0)
    a = hold_action(u.gripper.width(u.data))
    env.step(a)  # warm-up (allocations, first solves)
    t0 = time.perf_counter()
    sim = 0.0
    for _ in range(steps):
        _, _, te, tr, info = env.step(a)
        sim += 0.8
        if te or tr:
            env.reset(seed=1)
    env_rate = sim / (time.perf_counter() - t0)
    n = int(round(sim / u.model.opt.timestep))
    t0 = time.perf_counter()
    mujoco.mj_step(u.model, u.data, n)
    raw_rate = sim / (time.perf_counter() - t0)
    env.close()
    return env_rate, raw_rate


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--ids", type=lambda s: s.split(","), default=None)
    args = p.parse_args()
    ids = args.ids or registry.env_ids()
    print(f"{'env id':<44} {'env x real':>10} {'mj_step x real':>15} {'env/raw':>8} {'goal':>6}")
    for i in ids:
        env_rate, raw_rate = measure(i, args.steps)
        emb = i.split("/")[1].rsplit("-", 2)[1]
        goal = GOALS.get(emb, float("nan"))
        flag = "ok" if env_rate >= goal else "BELOW"
        print(f"{i:<44} {env_rate:>10.1f} {raw_rate:>15.1f} {env_rate / raw_rate:>8.2f} {goal:>5.0f}x {flag}")


if __name__ == "__main__":
    main()
