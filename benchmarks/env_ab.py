"""The env's speed against raw ``mj_step``, the reference code against the compiled, interleaved.

On a shared machine whose speed drifts within a minute (raw ``mj_step`` on one scene has read
24x and 65x real time in one session), figures taken one after the other compare the machine's
moods as much as the code. Here, per embodiment, four things run in turns, step by step, in
one process: the env built with the reference code (``$UMIABLE_COMPILED=0``: the per-tick
calls, the numpy and Pinocchio paths the compiled code replaced), the same env built compiled,
bare ``mujoco.mj_step`` for the same simulated time on a copy of the compiled env's state with
its last inputs held (``raw``: the baseline), and the step's own physics replayed
(``replay``: every ``mj_step`` call of the compiled env's step, with the inputs it had,
controls, applied forces, mocap poses and the rest of ``mjSTATE_USER``, from the state the
step began at; recorded on a twin env, untimed, so the timed env carries no recorder, and
stepping MuJoCo through the bindings, which the recorder sees: the same steps as the
compiled env's native loop, bit for bit).
Both envs start from the same seed and take the same actions (``--action hold``: hold the pose;
``moving``: a fixed sequence that moves, turns and opens and closes the gripper), so each turn
compares like with like, and a drift of the machine's speed falls on all alike. Printed
per control tick (40 per env step): the median over ``--steps`` turns of each, the compiled
env's speed-up, env / raw for both codes (the headline figure: 1 is the speed of the physics)
and env / replay for the compiled code.

``raw`` and ``replay`` differ because held inputs are not the episode's: with the gripper's
target held, contacts settle and the solver has less to do, and a UAM with its wrench held
drifts off. ``replay`` is the physics the env cannot do without: its ratio is the share of the
env's time that is physics. The replay ends on the twin's state bit for bit (checked every
turn; a turn that does not is reported).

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

COMPILED_ENV = "UMIABLE_COMPILED"  # umiable_bench.embodiment's switch, read when an env is built
NATIVE_ENV = "UMIABLE_NATIVE_STEP"  # embodiments.native's switch, read at reset
TICKS_PER_STEP = 40


def _make(env_id: str, compiled: bool):
    old = os.environ.get(COMPILED_ENV)
    os.environ[COMPILED_ENV] = "1" if compiled else "0"
    try:
        return gym.make(env_id)
    finally:
        if old is None:
            del os.environ[COMPILED_ENV]
        else:
            os.environ[COMPILED_ENV] = old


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


@contextlib.contextmanager
def stepped_by_the_bindings():
    """Envs reset inside step MuJoCo through the bindings' ``mujoco.mj_step`` (which the
    recorder sees), not natively (``embodiments/native.py``: the same steps, bit for bit)."""
    old = os.environ.get(NATIVE_ENV)
    os.environ[NATIVE_ENV] = "0"
    try:
        yield
    finally:
        if old is None:
            del os.environ[NATIVE_ENV]
        else:
            os.environ[NATIVE_ENV] = old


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
    envs = {"reference": _make(env_id, False), "compiled": _make(env_id, True)}
    twin = _make(env_id, True)  # takes the same steps with a recorder on, untimed
    for e in envs.values():
        e.reset(seed=seed)
    with stepped_by_the_bindings():
        twin.reset(seed=seed)
    u, tw = envs["compiled"].unwrapped, twin.unwrapped
    acts = _actions(steps + 1, u.gripper.width(u.data), action, seed)
    for e in (*envs.values(), twin):
        e.step(acts[0])  # warm-up: first solves, kernels' caches
    raw_data, replay_data = copy.deepcopy(u.data), copy.deepcopy(tw.data)
    n_phys = int(round(0.8 / u.model.opt.timestep))
    times: dict[str, list[float]] = {"reference": [], "compiled": [], "raw": [], "replay": []}
    done, mismatched = False, 0
    for a in acts[1:]:
        for name, e in envs.items():
            t0 = time.perf_counter()
            _, _, term, trunc, _ = e.step(a)
            times[name].append(time.perf_counter() - t0)
            done = done or term or trunc
        mujoco.mj_copyData(raw_data, u.model, u.data)  # raw physics from where the env is now
        t0 = time.perf_counter()
        mujoco.mj_step(u.model, raw_data, n_phys)
        times["raw"].append(time.perf_counter() - t0)
        mujoco.mj_copyData(replay_data, tw.model, tw.data)  # the twin's step, recorded, then replayed
        with recorded_physics() as calls:
            twin.step(a)
        times["replay"].append(replay_physics(tw.model, replay_data, calls))
        mismatched += not np.array_equal(physics_state(tw.model, replay_data), physics_state(tw.model, tw.data))
        if done:
            break
    for e in (*envs.values(), twin):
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
    print(f"{'embodiment':<14}{'turns':>6}{'reference':>11}{'compiled':>10}{'raw':>8}{'replay':>8}{'speed-up':>10}"
          f"{'env/raw ref':>13}{'env/raw comp':>14}{'env/replay comp':>17}")
    for emb in args.embodiments:
        r = measure(f"umiable/{args.task}-{emb}-v0", args.steps, args.action, args.seed)
        print(f"{emb:<14}{r['turns']:>6}{r['reference']:>11.3f}{r['compiled']:>10.3f}{r['raw']:>8.3f}"
              f"{r['replay']:>8.3f}{r['reference'] / r['compiled']:>9.2f}x{r['raw'] / r['reference']:>13.2f}"
              f"{r['raw'] / r['compiled']:>14.2f}{r['replay'] / r['compiled']:>17.2f}"
              + (f"  ({r['mismatched']} turn(s) whose replay left the twin's state)" if r["mismatched"] else ""),
              flush=True)

if __name__ == "__main__":
    main()
