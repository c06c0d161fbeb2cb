"""The env's speed against MuJoCo's own physics of the same steps, interleaved.

On a shared machine whose speed drifts within a minute (raw ``mj_step`` on one scene has read
24x and 65x real time in one session), figures taken one after the other compare the machine's
moods as much as the code. Here, per embodiment, three things run in turns, step by step, in
one process: the env, bare ``mujoco.mj_step`` for the same simulated time on a copy of the
env's state with its last inputs held (``raw``: the baseline), and the step's own physics
replayed (``replay``: every ``mj_step`` call of the env's step, with the inputs it had,
controls, applied forces, mocap poses and the rest of ``mjSTATE_USER``, from the state the
step began at; recorded on a twin env, untimed, so the timed env carries no recorder).
The env takes the same actions (``--action hold``: hold the pose; ``moving``: a fixed sequence
that moves, turns and opens and closes the gripper) from the same seed, so a drift of the
machine's speed falls on all three alike. Printed per control tick (40 per env step): the
median over ``--steps`` turns of each, raw / env (the headline figure: 1 is the speed of the
physics) and replay / env (the share of the env's time that is physics). Run it in two
checkouts in turns to compare their codes: the ratios carry the machine's speed out.

``raw`` and ``replay`` differ because held inputs are not the episode's: with the gripper's
target held, contacts settle and the solver has less to do, and a UAM with its wrench held
drifts off. The replay ends on the twin's state bit for bit (checked every turn; a turn that
does not is reported).

    python benchmarks/env_ab.py [--task PegInHole] [--embodiments Oracle,UR10e,UAM,UAMDisturbed]
        [--steps 12] [--action moving] [--seed 2000]
"""
from __future__ import annotations

import argparse
import contextlib
import copy
import os
import statistics
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

import umiable_bench  # noqa: E402,F401
from umiable_bench import geometry as geo  # noqa: E402

TICKS_PER_STEP = 40


def _actions(n: int, width: float, kind: str, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        a = np.zeros((16, 10))
        a[:, 3] = a[:, 7] = 1.0
        a[:, 9] = width
        if kind == "moving":
            s = np.arange(1, 17)[:, None] / 16
            a[:, :3] = s * rng.uniform(-0.03, 0.03, 3)
            R = np.stack([geo.rot_z(x) for x in s[:, 0] * rng.uniform(-0.2, 0.2)])
            a[:, 3:6], a[:, 6:9] = R[:, :, 0], R[:, :, 1]
            a[:, 9] = rng.uniform(0.0, 0.08)
        out.append(a)
    return out


_USER = mujoco.mjtState.mjSTATE_USER  # what mj_step reads besides the physics state
_STATE = mujoco.mjtState.mjSTATE_INTEGRATION


@contextlib.contextmanager
def recorded_physics():
    """Every ``mujoco.mj_step`` call made inside the block: ``(inputs, nstep)``, the inputs
    (``mjSTATE_USER``) as the call found them."""
    calls: list[tuple[np.ndarray, int]] = []
    real = mujoco.mj_step

    def step(m, d, nstep=1):
        buf = np.empty(mujoco.mj_stateSize(m, _USER))
        mujoco.mj_getState(m, d, buf, _USER)
        calls.append((buf, nstep))
        real(m, d, nstep)

    mujoco.mj_step = step
    try:
        yield calls
    finally:
        mujoco.mj_step = real


def replay_physics(m, d, calls) -> float:
    """The recorded calls again on ``d`` (at the state they began from): seconds in ``mj_step``."""
    total = 0.0
    for buf, nstep in calls:
        mujoco.mj_setState(m, d, buf, _USER)
        t0 = time.perf_counter()
        mujoco.mj_step(m, d, nstep)
        total += time.perf_counter() - t0
    return total


def physics_state(m, d) -> np.ndarray:
    out = np.empty(mujoco.mj_stateSize(m, _STATE))
    mujoco.mj_getState(m, d, out, _STATE)
    return out


def measure(env_id: str, steps: int, action: str, seed: int) -> dict[str, float]:
    env = gym.make(env_id)
    twin = gym.make(env_id)  # takes the same steps with a recorder on, untimed
    for e in (env, twin):
        e.reset(seed=seed)
    u, tw = env.unwrapped, twin.unwrapped
    acts = _actions(steps + 1, u.gripper.width(u.data), action, seed)
    for e in (env, twin):
        e.step(acts[0])  # warm-up: first solves, kernels' caches
    raw_data, replay_data = copy.deepcopy(u.data), copy.deepcopy(tw.data)
    n_phys = int(round(0.8 / u.model.opt.timestep))
    times: dict[str, list[float]] = {"env": [], "raw": [], "replay": []}
    mismatched = 0
    for a in acts[1:]:
        t0 = time.perf_counter()
        _, _, term, trunc, _ = env.step(a)
        times["env"].append(time.perf_counter() - t0)
        mujoco.mj_copyData(raw_data, u.model, u.data)  # raw physics from where the env is now
        t0 = time.perf_counter()
        mujoco.mj_step(u.model, raw_data, n_phys)
        times["raw"].append(time.perf_counter() - t0)
        mujoco.mj_copyData(replay_data, tw.model, tw.data)  # the twin's step, recorded, then replayed
        with recorded_physics() as calls:
            twin.step(a)
        times["replay"].append(replay_physics(tw.model, replay_data, calls))
        mismatched += not np.array_equal(physics_state(tw.model, replay_data), physics_state(tw.model, tw.data))
        if term or trunc:
            break
    for e in (env, twin):
        e.close()
    return ({k: 1000 * statistics.median(v) / TICKS_PER_STEP for k, v in times.items()}
            | {"turns": len(times["raw"]), "mismatched": mismatched})


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="PegInHole")
    p.add_argument("--embodiments", type=lambda s: s.split(","), default=["Oracle", "UR10e", "UAM", "UAMDisturbed"])
    p.add_argument("--steps", type=int, default=12)
    p.add_argument("--action", choices=("hold", "moving"), default="moving")
    p.add_argument("--seed", type=int, default=2000)
    args = p.parse_args()
    print(f"{args.task}, {args.action} actions, seed {args.seed}; per control tick, ms (median over the turns)")
    print(f"{'embodiment':<14}{'turns':>6}{'env':>8}{'raw':>8}{'replay':>8}{'raw/env':>9}{'replay/env':>12}")
    for emb in args.embodiments:
        r = measure(f"umiable/{args.task}-{emb}-v0", args.steps, args.action, args.seed)
        print(f"{emb:<14}{r['turns']:>6}{r['env']:>8.3f}{r['raw']:>8.3f}{r['replay']:>8.3f}"
              f"{r['raw'] / r['env']:>9.2f}{r['replay'] / r['env']:>12.2f}"
              + (f"  ({r['mismatched']} turn(s) whose replay left the twin's state)" if r["mismatched"] else ""),
              flush=True)


if __name__ == "__main__":
    main()
