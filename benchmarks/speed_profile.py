"""Where the time of an episode goes: per 20 ms control tick for each embodiment, and per policy
call for DP and EADP.

**Ticks.** An env of each embodiment is driven by the shipped DP policy of ``--task`` (so the
controller sees the references an evaluation gives it, not a held pose) for ``--steps`` env
steps after a reset on a validation seed; the embodiment's own methods, ``mujoco.mj_step``
and the env's ``step`` are wrapped with wall-clock timers, and so are parts of the env's own
glue (the step's ``Reference.from_action``, the task's ``success`` and ``state_summary``, the
observation's frames), while the policy's calls are not counted. Printed per control tick (50 Hz: 40 per env step): the env step's total and, inside
it, each wrapped method's inclusive time (a method that calls another includes it), and
"env glue" (the step minus control and physics), beside raw ``mj_step`` over the same
simulated time on the same scene with the first inputs held (the ratio env / raw is how far
the env is from the speed of the physics: the headline figure) and beside the episode's own
physics replayed (every ``mj_step`` call of the profiled steps, with the inputs it had, from
the start state: ``env_ab.replay_physics``; recorded on a twin env that takes the same actions
untimed, and checked to end on the profiled env's state bit for bit). Inside the env,
``mj_step`` itself runs slower than the same calls back to back (the controller's and the
interpreter's work between calls evicts its data from the caches), so even env / replay
cannot reach 1 while anything runs between physics steps.

**Policy calls.** From a start state of each embodiment, ``--calls`` calls at batch 1 of DP
and of EADP (the leaderboard's, clipped lambda 1.5): per call the total, the network's
evaluations, the DDIM steps and, for EADP, the guidance (``tracking_cost`` forward and its
backward through the normalised sample).

    python benchmarks/speed_profile.py [--task PegInHole] [--embodiments Oracle,UR10e,UAM,UAMDisturbed]
        [--steps 6] [--calls 5] [--seed 2000]

Figures vary about 2x from day to day on these machines: compare ratios measured in one run.
"""
from __future__ import annotations

import argparse
import collections
import contextlib
import copy
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

import umiable_bench  # noqa: E402,F401
from umiable_bench.baselines import load_policy  # noqa: E402
from umiable_bench.reference import CONTROL_DT, Reference  # noqa: E402

# a sibling script's helpers
from env_ab import physics_state, recorded_physics, replay_physics  # noqa: E402

TICKS_PER_STEP = int(round(0.8 / CONTROL_DT))


class Timers:
    """Wall-clock seconds and calls per name, from wrapped callables."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = collections.defaultdict(float)
        self.calls: dict[str, int] = collections.defaultdict(int)
        self.on = True

    def wrap(self, name: str, fn):
        def timed(*a, **kw):
            if not self.on:
                return fn(*a, **kw)
            t0 = time.perf_counter()
            try:
                return fn(*a, **kw)
            finally:
                self.seconds[name] += time.perf_counter() - t0
                self.calls[name] += 1
        return timed


def _own_methods(obj) -> list[str]:
    """The names of the methods ``obj``'s class (and its bases up to Embodiment) define."""
    from umiable_bench.embodiment import Embodiment

    names = []
    for cls in type(obj).__mro__:
        if cls in (Embodiment, object):
            break
        for k, v in vars(cls).items():
            if callable(v) and not k.startswith("__") and k not in names and k != "tracking_cost":
                names.append(k)
    return names


@contextlib.contextmanager
def patched(obj, name, value):
    # a class's own attribute is put back as it was (a classmethod as the descriptor, not bound)
    old = vars(obj)[name] if isinstance(obj, type) and name in vars(obj) else getattr(obj, name)
    setattr(obj, name, value)
    try:
        yield
    finally:
        setattr(obj, name, old)


def profile_ticks(task: str, emb: str, steps: int, seed: int) -> dict[str, float]:
    env = gym.make(f"umiable/{task}-{emb}-v0")
    u = env.unwrapped
    policy = load_policy(task, "dp")
    obs, _ = env.reset(seed=seed)
    start = copy.deepcopy(u.data)  # the raw baseline steps the same scene from the same state
    gen = torch.Generator().manual_seed(seed)
    timers = Timers()
    e = u.embodiment
    for name in _own_methods(e):
        setattr(e, name, timers.wrap(f"embodiment.{name}", getattr(e, name)))
    for attr in ("_qp", "qp", "_ik"):  # the solvers the controllers hold, where they have one
        solver = getattr(e, attr, None)
        for meth in ("solve_raw", "solve"):
            if solver is not None and hasattr(solver, meth):
                setattr(solver, meth, timers.wrap(f"embodiment.{attr}.{meth}", getattr(solver, meth)))
    # parts of the env's own glue: the step's reference (sampled once a step), the task's
    # checks (success at every waypoint, the summary once a step) and the observation's frames
    t = u.task
    for name in ("success", "state_summary"):
        setattr(t, name, timers.wrap(f"task.{name}", getattr(t, name)))
    u._frame = timers.wrap("env._frame", u._frame)
    real_step = mujoco.mj_step
    n_done, actions = 0, []
    with (patched(mujoco, "mj_step", timers.wrap("mujoco.mj_step", real_step)),
          patched(Reference, "from_action", staticmethod(timers.wrap("Reference.from_action", Reference.from_action)))):
        for _ in range(steps):
            timers.on = False
            a = policy.act(obs, env, generator=gen)
            actions.append(a)
            timers.on = True
            t0 = time.perf_counter()
            obs, _, term, trunc, _ = env.step(a)
            timers.seconds["env.step"] += time.perf_counter() - t0
            n_done += 1
            if term or trunc:
                break
    ticks = n_done * TICKS_PER_STEP
    # raw mj_step over the same simulated time on the same scene, from the episode's start
    # state with its first controls held (contacts as the episode starts them)
    m, d = u.model, start
    n_phys = int(round(n_done * 0.8 / m.opt.timestep))
    t0 = time.perf_counter()
    mujoco.mj_step(m, d, n_phys)
    raw = time.perf_counter() - t0
    replayed, same = _replayed_physics(task, emb, seed, actions, physics_state(u.model, u.data))
    total = timers.seconds["env.step"]
    print(f"\n{task}-{emb}: {n_done} env steps = {ticks} control ticks (seed {seed}); per tick, ms:")
    print(f"  env.step total          {1000 * total / ticks:8.3f}   ({n_done * 0.8 / total:.1f}x real time)")
    rows = sorted(((k, v) for k, v in timers.seconds.items() if k != "env.step"), key=lambda kv: -kv[1])
    for k, v in rows:
        print(f"  {k:<24}{1000 * v / ticks:8.3f}   ({timers.calls[k] / ticks:.2f} calls per tick)")
    # the embodiment's share: its control and its physics step (the UR10e's 500 Hz servo loop
    # runs in physics_step; the others' physics step is MuJoCo's steps)
    sec = timers.seconds
    mj = sec.get("mujoco.mj_step", 0.0)
    robot = sec.get("embodiment.control", 0.0) + sec.get("embodiment.physics_step", mj)
    print(f"  controller excluding mj_step        {1000 * (robot - mj) / ticks:8.3f}")
    print(f"  env glue (step - controller - mj_step) {1000 * (total - robot) / ticks:8.3f}")
    print(f"  raw mj_step, same simulated time    {1000 * raw / ticks:8.3f}   ({n_done * 0.8 / raw:.0f}x real time); "
          f"env / raw = {raw / total:.3f}")
    inside = f" (mj_step inside the env: {mj / max(replayed, 1e-12):.2f}x it)"
    print(f"  the episode's physics replayed        {1000 * replayed / ticks:8.3f}  {inside} env / replay = "
          f"{replayed / total:.3f}" + ("" if same else "  (the replay did NOT end on the env's state)"))
    return {"tick": 1000 * total / ticks, "controller": 1000 * (robot - mj) / ticks, "env_raw": raw / total,
            "env_replay": replayed / total}


def _replayed_physics(task: str, emb: str, seed: int, actions, end_state) -> tuple[float, bool]:
    """The profiled steps' physics again: a twin env takes the same actions from the same
    reset with its ``mj_step`` calls recorded (untimed); they are replayed from its start state.
    Returns the seconds in ``mj_step`` and whether the replay ended on ``end_state``."""
    twin = gym.make(f"umiable/{task}-{emb}-v0")
    twin.reset(seed=seed)
    tw = twin.unwrapped
    start = copy.deepcopy(tw.data)
    with recorded_physics() as calls:
        for a in actions:
            twin.step(a)
    seconds = replay_physics(tw.model, start, calls)
    same = np.array_equal(physics_state(tw.model, start), end_state)
    twin.close()
    return seconds, same


def profile_calls(task: str, emb: str, calls: int, seed: int) -> dict[str, float]:
    env = gym.make(f"umiable/{task}-{emb}-v0")
    obs, _ = env.reset(seed=seed)
    out = {}
    for method in ("dp", "eadp"):
        pol = load_policy(task, method, guidance_scale=1.5)
        timers = Timers()
        d = pol.dp
        denoiser = d.denoiser
        with contextlib.ExitStack() as st:
            st.enter_context(patched(d, "denoiser", lambda denoiser=denoiser: timers.wrap("network", denoiser())))
            st.enter_context(patched(d, "_ddim_update", timers.wrap("DDIM update", d._ddim_update)))
            if method == "eadp":
                from umiable_bench.baselines.eadp import TrackingGuidance

                st.enter_context(patched(TrackingGuidance, "cost_and_grad",
                                         timers.wrap("guidance.cost_and_grad", TrackingGuidance.cost_and_grad)))
                st.enter_context(patched(env.unwrapped, "tracking_cost",
                                         timers.wrap("env.tracking_cost (forward)", env.unwrapped.tracking_cost)))
            pol.act(obs, env, generator=torch.Generator().manual_seed(0))  # warm-up, not counted
            timers.seconds.clear(), timers.calls.clear()
            t0 = time.perf_counter()
            for i in range(calls):
                pol.act(obs, env, generator=torch.Generator().manual_seed(i))
            total = time.perf_counter() - t0
        out[method] = 1000 * total / calls
        print(f"\n{task}-{emb} {method} ({type(d.denoiser()).__name__} network): {out[method]:.1f} ms per call at batch 1 "
              f"({calls} calls)")
        for k, v in sorted(timers.seconds.items(), key=lambda kv: -kv[1]):
            print(f"  {k:<30}{1000 * v / calls:8.2f} ms   ({timers.calls[k] / calls:.0f} per call)")
    print(f"  EADP / DP per call: {out['eadp'] / out['dp']:.2f}")
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="PegInHole")
    ap.add_argument("--embodiments", default="Oracle,UR10e,UAM,UAMDisturbed")
    ap.add_argument("--steps", type=int, default=6, help="env steps per embodiment (default 6)")
    ap.add_argument("--calls", type=int, default=5, help="policy calls per method (default 5)")
    ap.add_argument("--seed", type=int, default=2000)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    np.set_printoptions(precision=3)
    embs = args.embodiments.split(",")
    ticks, calls = {}, {}
    for emb in embs:
        ticks[emb] = profile_ticks(args.task, emb, args.steps, args.seed)
    for emb in embs:
        if emb != "Oracle":
            calls[emb] = profile_calls(args.task, emb, args.calls, args.seed)
    print("\n==================== summary (ms; ratios in this run)")
    print(f"{'embodiment':14s} {'tick':>7s} {'control':>8s} {'env/raw':>8s} {'env/replay':>11s} "
          f"{'DP':>7s} {'EADP':>7s} {'EADP/DP':>8s}")
    for emb in embs:
        t, c = ticks[emb], calls.get(emb)
        pol = (f" {c['dp']:7.1f} {c['eadp']:7.1f} {c['eadp'] / c['dp']:8.2f}" if c else "")
        print(f"{emb:14s} {t['tick']:7.3f} {t['controller']:8.3f} {t['env_raw']:8.3f} {t['env_replay']:11.3f}{pol}")


if __name__ == "__main__":
    main()
