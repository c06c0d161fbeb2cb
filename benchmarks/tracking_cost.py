"""Timing of ``tracking_cost`` + backward (and of ``tracking_cost_grad``, the same cost and
gradient without torch, where the embodiment has it) and of one 50 Hz control step, per embodiment.

For each embodiment with a controller: B in {1, 16, 32} actions of H = 16 waypoints (smooth
random trajectories around the current pose, fast enough that some speed limits bind), both
gradient modes, and each rollout solver where there is a choice; then the median time of one
control step. Run on one core (torch and BLAS threads pinned to 1).

Goals (issue text): UR10e B = 32 exact cost + gradient < 10 ms, control step < 0.5 ms;
UAM B = 32 < 30 ms, one MPC control solve (median) < 2 ms.

    python benchmarks/tracking_cost.py [--embodiments UR10e,UAM] [--repeats 20]
"""
from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

import umiable_bench  # noqa: E402,F401
from umiable_bench import geometry as geo  # noqa: E402
from umiable_bench.reference import CONTROL_DT, Reference  # noqa: E402

torch.set_num_threads(1)
SOLVERS = {"UR10e": ("active_set", "proxsuite"), "UAM": ("active_set", "proxsuite"),
           "UAMDisturbed": ("active_set", "proxsuite")}


def random_actions(B: int, rng: np.random.Generator, speed: float = 0.6) -> torch.Tensor:
    a = np.zeros((B, 16, 10))
    for b in range(B):
        v = rng.normal(size=3)
        v *= speed / np.linalg.norm(v)
        w = rng.normal(size=3) * 0.8
        curve = rng.normal(size=3) * 0.3
        for k in range(16):
            t = 0.1 * (k + 1)
            a[b, k, :9] = geo.pose_to_vec9(geo.make_pose(v * t + curve * t * t, geo.so3_exp(w * t)))
            a[b, k, 9] = 0.04
    return torch.tensor(a, dtype=torch.float32)


def median_ms(fn, repeats: int) -> float:
    fn()  # warm-up
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(ts))


def bench(emb_name: str, repeats: int) -> None:
    env = gym.make(f"umiable/PegInHole-{emb_name}-v0")
    env.reset(seed=0)
    u = env.unwrapped
    rng = np.random.default_rng(0)
    solvers = SOLVERS.get(emb_name, (None,))
    print(f"\n{emb_name}: tracking_cost + backward, H = 16 (median of {repeats}, ms)")
    numpy_grad = getattr(u.embodiment, "tracking_cost_grad", None)  # the guidance's torch-free path
    print(f"{'B':>4} {'gradient':>8} {'solver':>11} {'forward':>9} {'fwd+bwd':>9} {'numpy':>9}")
    for B in (1, 16, 32):
        A = random_actions(B, rng)
        a_np = A.numpy().astype(np.float64)
        for gradient in ("exact", "frozen"):
            for solver in solvers:
                kw = {"solver": solver} if solver else {}

                def fwd():
                    with torch.no_grad():
                        u.embodiment.tracking_cost(u.model, u.data, A, gradient=gradient, **kw)

                def fwd_bwd():
                    x = A.clone().requires_grad_(True)
                    c = u.embodiment.tracking_cost(u.model, u.data, x, gradient=gradient, **kw)
                    c.sum().backward()

                # tracking_cost_grad: the same cost and gradient (the active-set solver), no torch
                fast = "-"
                if callable(numpy_grad) and solver in (None, "active_set"):
                    fast = f"{median_ms(lambda: numpy_grad(u.model, u.data, a_np, gradient=gradient), repeats):.2f}"
                print(f"{B:>4} {gradient:>8} {solver or '-':>11} {median_ms(fwd, repeats):>9.2f} "
                      f"{median_ms(fwd_bwd, repeats):>9.2f} {fast:>9}")
    # one 50 Hz control step toward a reference 2 cm away
    T = u.embodiment.ee_pose(u.data)
    a = random_actions(1, rng, speed=0.2)[0].numpy().astype(float)
    ref = Reference.from_action(T, a, 0.0)
    state = u.data.qpos.copy()

    def control():
        u.embodiment.control(u.model, u.data, ref, 0.0)

    ms = median_ms(control, max(200, repeats * 10))
    u.data.qpos[:] = state
    print(f"one control step: {ms * 1e3:.0f} us (the 50 Hz budget is {CONTROL_DT * 1e3:.0f} ms)")
    if hasattr(u.embodiment, "_problem"):  # the MPC: split the step into set-up and solve
        from umiable_bench.embodiments.box_qp import ProxsuiteBoxQP

        cfg = u.embodiment.control_config
        prob, _ = u.embodiment._problem(u.data, cfg)
        qp = ProxsuiteBoxQP(prob.n)
        g = prob.linear_term(prob.reference_residuals(*[v[None] for v in ref.sample(
            cfg.dt * np.arange(1, cfg.horizon + 1))[:2]]))
        build = median_ms(lambda: u.embodiment._problem(u.data, cfg), 100)
        solve = median_ms(lambda: qp.solve_raw(prob.H[None], g, prob.lb[None], prob.ub[None], slots=[0]), 200)
        print(f"  of which: linearise + condense {build * 1e3:.0f} us, ProxSuite solve (n = {prob.n}, "
              f"warm) {solve * 1e3:.0f} us")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--embodiments", type=lambda s: s.split(","), default=["UR10e", "UAM"])
    p.add_argument("--repeats", type=int, default=20)
    args = p.parse_args()
    for e in args.embodiments:
        bench(e, args.repeats)


if __name__ == "__main__":
    main()
