"""A step's ticks a span in one compiled call against the same ticks one by one, interleaved.

``Embodiment.tick_runner`` gives an env the Oracle's and the UR10e's control ticks a span in
one compiled call (the controller, the fingers, the physics, the state check); without it the
env runs each tick through the embodiment's compiled methods. Here two envs of each pair, one
with its runner and one without, start from the same seed and take the same actions
(``env_ab``'s ``--action``: ``moving`` or ``hold``), step for step in alternating order, so a
drift of the machine's speed falls on both alike. Every step is checked to give both the same
observation, reward, flags and info and to leave MuJoCo in the same state, bit for bit (a
step that does not stops the run with an error). Printed per env step (40 ticks): the median
wall time of each over the steps taken and their ratio.

    python benchmarks/tick_runner.py [--tasks PegInHole,OpenAndRetrieve,RotateValve,PickAndPlace]
        [--embodiments Oracle,UR10e] [--steps 30] [--action moving] [--seed 2000]
"""
from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import umiable_bench  # noqa: E402,F401
from env_ab import _actions  # noqa: E402  (a sibling script's)

TASKS = ("PegInHole", "OpenAndRetrieve", "RotateValve", "PickAndPlace")


def _same(x, y) -> bool:
    if isinstance(x, dict):
        return x.keys() == y.keys() and all(_same(x[k], y[k]) for k in x)
    if isinstance(x, (list, tuple)):
        return len(x) == len(y) and all(_same(a, b) for a, b in zip(x, y))
    if isinstance(x, np.ndarray):
        return x.dtype == y.dtype and np.array_equal(x, y, equal_nan=True)
    if isinstance(x, float) and x != x:
        return y != y
    return x == y


def _state(u) -> np.ndarray:
    d = u.data
    return np.concatenate([d.qpos, d.qvel, d.act, d.ctrl, d.mocap_pos.ravel(), d.mocap_quat.ravel(), [d.time]])


def measure(env_id: str, steps: int, action: str, seed: int) -> dict[str, float]:
    spans, ticks = gym.make(env_id).unwrapped, gym.make(env_id).unwrapped
    spans.reset(seed=seed)
    ticks.reset(seed=seed)
    if spans._tick_runner is None:
        raise SystemExit(f"{env_id} has no tick runner here (UMIABLE_COMPILED=0 or UMIABLE_NATIVE_STEP=0?)")
    ticks._tick_runner = None
    width = spans.gripper.width(spans.data)
    times: dict[str, list[float]] = {"spans": [], "ticks": []}
    for j, a in enumerate(_actions(steps, width, action, seed)):
        out = {}
        for name, env in (("spans", spans), ("ticks", ticks)) if j % 2 else (("ticks", ticks), ("spans", spans)):
            t0 = time.perf_counter()
            out[name] = env.step(a)
            times[name].append(time.perf_counter() - t0)
        if not (_same(out["spans"], out["ticks"]) and np.array_equal(_state(spans), _state(ticks))):
            raise SystemExit(f"{env_id}: step {j} differs between the runner and the per-tick loop")
        if out["spans"][2] or out["spans"][3]:
            break
    return {"steps": len(times["spans"]), **{k: 1000 * statistics.median(v) for k, v in times.items()}}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", default=",".join(TASKS))
    ap.add_argument("--embodiments", default="Oracle,UR10e")
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--action", choices=("moving", "hold"), default="moving")
    ap.add_argument("--seed", type=int, default=2000)
    args = ap.parse_args(argv)
    if args.steps < 1:
        ap.error(f"--steps {args.steps}: expected at least 1")
    print(f"{args.action} actions, seed {args.seed}; per env step (40 ticks), ms (median over the steps); "
          "every step the same bits both ways")
    print(f"{'pair':<28}{'steps':>6}{'per tick':>10}{'runner':>9}{'speed-up':>10}")
    for emb in args.embodiments.split(","):
        for task in args.tasks.split(","):
            r = measure(f"umiable/{task}-{emb}-v0", args.steps, args.action, args.seed)
            print(f"{task + '-' + emb:<28}{r['steps']:>6}{r['ticks']:>10.2f}{r['spans']:>9.2f}"
                  f"{r['ticks'] / r['spans']:>9.2f}x")


if __name__ == "__main__":
    main()
