"""The UAM's 50 Hz MPC QP, each way the tick can solve it, on the same ticks: condensed and
solved by ProxSuite (the tick's earlier solver) or by the dense exact solver
(``box_qp.ExactBoxQP``, ``tick_qp="exact"``), or on its stages by the Riccati active-set
solve (``mpc_kernels.tick``, ``tick_qp="riccati"``, the default).

An episode of ``--task`` on ``--embodiment`` is played by the shipped DP policy (the default
tick) for ``--steps`` env steps, recording every tick's inputs (the measured state, the joint
reference and the sampled EE reference); the recorded ticks are then solved again, in order,
each way as the tick runs it (ProxSuite warm-started from its previous solution at
``eps_abs`` 1e-6; the exact solvers from their previous active set). Each way's time per
tick includes what it needs built: the condensed problem (``MPCProblem``: linearisation,
condensing, the linear term) for the first two, everything for the Riccati solve. Printed per
way: mean and median ms per tick, the largest distance from the dense exact solution and the
largest objective gradient ``|H x + g|`` on that solution's free set (zero at the minimiser;
ProxSuite stops where it is below its ``eps_abs``); and how many ticks had a bound active.
Then the condensed QPs alone (their building left out), solved by the suite's exact
solver from the previous tick's active set (``box_qp.solve_box_qp``) and by MuJoCo's own
``mju_boxQP`` (a projected Newton method to its default tolerance, warm-started from the
previous tick's solution), with the same two distances.

    python benchmarks/tick_qp.py [--task OpenAndRetrieve] [--embodiment UAMDisturbed] [--seed 1007] [--steps 30]

Figures vary about 2x from day to day on these machines: compare the ways of one run.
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
from umiable_bench.agent import make_agent, run_episode  # noqa: E402
from umiable_bench.embodiments import box_qp  # noqa: E402
from umiable_bench.embodiments.uam import UAM  # noqa: E402


def record(env, task: str, seed: int, steps: int) -> list[tuple[np.ndarray, ...]]:
    """The inputs of every tick ``(qpos, qvel, act, theta_ref, p_ref, R_ref)`` of one DP
    episode (the first ``steps`` env steps)."""
    emb = env.unwrapped.embodiment
    if emb.tick_qp != "riccati":
        raise SystemExit(f"the tick runs {emb.tick_qp!r}, not the default riccati")
    ticks: list[tuple[np.ndarray, ...]] = []
    control = UAM.control

    def recording(self, model, data, ref, t):
        cfg = self.control_config
        p_ref, R_ref = ref.knots(t, cfg.dt, cfg.horizon)  # the knots the tick reads
        ticks.append((data.qpos.copy(), data.qvel.copy(), data.act.copy(), self.theta_ref.copy(), p_ref.copy(),
                      R_ref.copy()))
        return control(self, model, data, ref, t)

    UAM.control = recording
    try:
        agent = make_agent("dp")
        agent.prepare(task)
        run_episode(env, agent, seed, max_steps=steps)
    finally:
        UAM.control = control
    return ticks


def replay(env, way: str, ticks) -> tuple[np.ndarray, np.ndarray, list]:
    """Each recorded tick in order, solved ``way`` (``riccati``, ``exact`` or ``proxsuite``)
    with the tick's warm start: solutions ``(ticks, n)``, ms per tick and the condensed QPs."""
    u = env.unwrapped
    emb = u.embodiment
    emb.tick_qp = way
    emb._qp, emb._prev = emb._control_qp(), None
    d = mujoco.MjData(u.model)
    xs, ms, qps = [], [], []
    try:
        for qpos, qvel, act, theta_ref, p_ref, R_ref in ticks:
            d.qpos[:], d.qvel[:], d.act[:] = qpos, qvel, act
            emb.theta_ref = theta_ref
            t0 = time.perf_counter()
            if way == "riccati":
                x, _, _, _, ok = emb._solve_stages(d, p_ref, R_ref)
                x = x.copy() if ok else x  # (the tick's buffer, which the next tick overwrites)
            else:
                x, _, lo, hi, ok = emb._solve_condensed(d, p_ref, R_ref)
            ms.append((time.perf_counter() - t0) * 1e3)
            xs.append(x if ok else np.full(emb.control_config.n_inputs * 10, np.nan))
            if way == "exact":
                prob, _ = emb._problem(d, emb.control_config, rows=False)
                qps.append((prob.H, prob.linear_term_at(p_ref, R_ref), lo, hi))
    finally:
        emb.tick_qp = "riccati"
    return np.array(xs), np.array(ms), qps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="OpenAndRetrieve")
    ap.add_argument("--embodiment", default="UAMDisturbed", choices=("UAM", "UAMDisturbed"))
    ap.add_argument("--seed", type=int, default=1007)
    ap.add_argument("--steps", type=int, default=30)
    a = ap.parse_args()
    env = gym.make(f"umiable/{a.task}-{a.embodiment}-v0")
    ticks = record(env, a.task, a.seed, a.steps)
    print(f"one OpenBLAS thread: {box_qp.single_thread_blas()}")
    replay(env, "riccati", ticks[:50])  # warm-up
    exact_x, _, qps = replay(env, "exact", ticks)  # the reference solution
    bound = sum(bool(np.any((x <= lo) | (x >= hi))) for x, (_, _, lo, hi) in zip(exact_x, qps))
    print(f"{a.task}-{a.embodiment}, seed {a.seed}: {len(ticks)} ticks of a {exact_x.shape[1]}-variable QP, "
          f"{bound} ({100 * bound / len(ticks):.0f}%) with a bound active")
    names = {"proxsuite": "condensed, proxsuite 1e-6", "exact": "condensed, exact (dense)",
             "riccati": "stages, exact (Riccati)"}
    for way, name in names.items():
        x, ms, _ = replay(env, way, ticks)
        kkt = []
        for xi, xe, (H, g, lo, hi) in zip(x, exact_x, qps):
            r = H @ xi + g
            free = (xe > lo) & (xe < hi)  # the exact solution's free set
            kkt.append(np.abs(r[free]).max() if free.any() else 0.0)
        print(f"  {name:26s} {ms.mean():.3f} ms mean, {np.median(ms):.3f} median per tick; "
              f"from the exact solution {np.nanmax(np.abs(x - exact_x)):.1e}; "
              f"largest gradient on the free set {np.nanmax(kkt):.1e}")
    print("  the condensed QPs alone:")
    for name, solve in (("box_qp.solve_box_qp", _solve_box_qp()), ("mujoco.mju_boxQP", _mju_box_qp())):
        x, ms = [], []
        for H, g, lo, hi in qps:
            t0 = time.perf_counter()
            x.append(solve(H, g, lo, hi))
            ms.append((time.perf_counter() - t0) * 1e3)
        x, ms = np.array(x), np.array(ms)
        kkt = [np.abs((H @ xi + g)[(xe > lo) & (xe < hi)]).max(initial=0.0)
               for xi, xe, (H, g, lo, hi) in zip(x, exact_x, qps)]
        print(f"  {name:26s} {ms.mean():.3f} ms mean, {np.median(ms):.3f} median per QP; "
              f"from the exact solution {np.nanmax(np.abs(x - exact_x)):.1e}; "
              f"largest gradient on the free set {np.nanmax(kkt):.1e}")


def _solve_box_qp():
    """The exact solver, each QP started from the previous one's active set."""
    guess = None

    def solve(H, g, lo, hi):
        nonlocal guess
        sol = box_qp.solve_box_qp(H[None], g[None], lo[None], hi[None], guess)
        guess = sol.active
        return sol.x[0]
    return solve


def _mju_box_qp():
    """``mju_boxQP``, each QP warm-started from the previous one's solution (MuJoCo reads the
    lower triangle of ``H``; its free set's Cholesky factor comes back in ``R``)."""
    state: dict[str, np.ndarray] = {}

    def solve(H, g, lo, hi):
        n = g.shape[0]
        if "x" not in state:
            state.update(x=np.zeros(n), R=np.zeros((n, n + 7)), index=np.zeros(n, dtype=np.int32))
        rank = mujoco.mju_boxQP(state["x"], state["R"], state["index"], np.ascontiguousarray(H), g, lo, hi)
        return state["x"].copy() if rank >= 0 else np.full(n, np.nan)
    return solve


if __name__ == "__main__":
    main()
