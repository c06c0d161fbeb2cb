"""The UAM's 50 Hz MPC QP: ProxSuite (the tick before issue 18) against the exact solver the
tick runs now (``box_qp.ExactBoxQP``), on the same QPs.

An episode of ``--task`` on ``--embodiment`` is played by the shipped DP policy (the exact tick)
for ``--steps`` env steps, recording every tick's QP (H, g, bounds); the recorded sequence is
then solved again, in order, by each solver as the tick runs it (ProxSuite warm-started from
its previous solution at ``eps_abs`` 1e-6; the exact solver from its previous active set).
Printed per solver: mean and median ms per tick, the largest distance from the exact solution
and the largest objective gradient ``|H x + g|`` on the exact solution's free set (zero at the
minimiser; ProxSuite stops where it is below its ``eps_abs``); and how many ticks had a bound
active.

    python benchmarks/tick_qp.py [--task OpenAndRetrieve] [--embodiment UAMDisturbed] [--seed 1007] [--steps 30]

Figures vary about 2x from day to day on these machines: compare the two solvers of one run.
"""
from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import umiable_bench  # noqa: E402,F401
from umiable_bench.agent import make_agent, run_episode  # noqa: E402
from umiable_bench.embodiments import box_qp  # noqa: E402


def record(task: str, embodiment: str, seed: int, steps: int) -> list[tuple[np.ndarray, ...]]:
    """The tick QPs ``(H, g, lb, ub)`` of one DP episode (the first ``steps`` env steps)."""
    env = gym.make(f"umiable/{task}-{embodiment}-v0")
    emb = env.unwrapped.embodiment
    if emb.tick_qp != "exact":
        raise SystemExit(f"the {embodiment} tick runs {emb.tick_qp!r}; run with UMIABLE_COMPILED unset or 1")
    qps: list[tuple[np.ndarray, ...]] = []
    solve = box_qp.ExactBoxQP.solve_raw

    def recording(self, H, g, lo, hi, slots=None):
        qps.append((H[0].copy(), g[0].copy(), lo[0].copy(), hi[0].copy()))
        return solve(self, H, g, lo, hi, slots)

    box_qp.ExactBoxQP.solve_raw = recording
    try:
        agent = make_agent("dp")
        agent.prepare(task)
        run_episode(env, agent, seed, max_steps=steps)
    finally:
        box_qp.ExactBoxQP.solve_raw = solve
    return qps


def replay(solver, qps) -> tuple[np.ndarray, np.ndarray]:
    """Each QP in order through ``solver`` (slot 0, as the tick): solutions and ms per QP."""
    xs, ms = [], []
    for H, g, lo, hi in qps:
        t0 = time.perf_counter()
        x, ok = solver.solve_raw(H[None], g[None], lo[None], hi[None], slots=[0])
        ms.append((time.perf_counter() - t0) * 1e3)
        xs.append(x[0] if ok[0] else np.full_like(g, np.nan))
    return np.array(xs), np.array(ms)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="OpenAndRetrieve")
    ap.add_argument("--embodiment", default="UAMDisturbed", choices=("UAM", "UAMDisturbed"))
    ap.add_argument("--seed", type=int, default=1007)
    ap.add_argument("--steps", type=int, default=30)
    a = ap.parse_args()
    print(f"one OpenBLAS thread: {box_qp.single_thread_blas()}")
    qps = record(a.task, a.embodiment, a.seed, a.steps)
    n = qps[0][1].size
    exact_x, _ = replay(box_qp.ExactBoxQP(n), qps)  # a warm-up pass, and the reference solution
    bound = sum(bool(np.any((x <= lo) | (x >= hi))) for x, (_, _, lo, hi) in zip(exact_x, qps))
    print(f"{a.task}-{a.embodiment}, seed {a.seed}: {len(qps)} ticks of a {n}-variable QP, "
          f"{bound} ({100 * bound / len(qps):.0f}%) with a bound active")
    solvers = {"proxsuite (1e-6, warm)": lambda: box_qp.ProxsuiteBoxQP(n, eps_abs=1e-6, update_preconditioner=False),
               "exact (ExactBoxQP)": lambda: box_qp.ExactBoxQP(n)}
    for name, make in solvers.items():
        x, ms = replay(make(), qps)
        kkt = []
        for xi, xe, (H, g, lo, hi) in zip(x, exact_x, qps):
            r = H @ xi + g
            free = (xe > lo) & (xe < hi)  # the exact solution's free set
            kkt.append(np.abs(r[free]).max() if free.any() else 0.0)
        print(f"  {name:24s} {ms.mean():.3f} ms mean, {np.median(ms):.3f} median per tick; "
              f"from the exact solution {np.nanmax(np.abs(x - exact_x)):.1e}; "
              f"largest gradient on the free set {np.nanmax(kkt):.1e}")


if __name__ == "__main__":
    main()
