"""Timing of the tracking cost with its gradient (``tracking_cost_grad``, the embodiment's
numpy adjoint, and ``tracking_cost`` + backward, its torch adapter) and of one 50 Hz control
step, per embodiment.

For each embodiment with a controller: B in {1, 16, 32} actions of H = 16 waypoints (smooth
random trajectories around the current pose, fast enough that some speed limits bind), both
gradient modes; then the median time of one control step. Run on one core (torch and BLAS threads pinned to 1).

Goals (issue text): UR10e B = 32 exact cost + gradient < 10 ms, control step < 0.5 ms;
UAM B = 32 < 30 ms, one MPC control solve (median) < 2 ms.

The control step's parts (the UAM's stage-wise tick, or its condensed fallback and that
fallback's linearisation and solve) are timed inside the same steps as the step, so they add up
to at most the step; the condensed QP timed on its own is printed apart, said to be no part of
the step.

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
    print(f"\n{emb_name}: the tracking cost and its gradient, H = 16 (median of {repeats}, ms)")
    print(f"{'B':>4} {'gradient':>8} {'numpy adjoint':>14} {'torch fwd+bwd':>14}")
    for B in (1, 16, 32):
        A = random_actions(B, rng)
        a_np = A.numpy().astype(np.float64)
        for gradient in ("exact", "frozen"):
            def adjoint():
                u.embodiment.tracking_cost_grad(u.model, u.data, a_np, gradient=gradient)

            def fwd_bwd():
                x = A.clone().requires_grad_(True)
                c = u.embodiment.tracking_cost(u.model, u.data, x, gradient=gradient)
                c.sum().backward()

            print(f"{B:>4} {gradient:>8} {median_ms(adjoint, repeats):>14.2f} {median_ms(fwd_bwd, repeats):>14.2f}")
    # one 50 Hz control step toward a reference 2 cm away
    T = u.embodiment.ee_pose(u.data)
    a = random_actions(1, rng, speed=0.2)[0].numpy().astype(float)
    ref = Reference.from_action(T, a, 0.0)
    state = u.data.qpos.copy()
    stats = control_step(u.embodiment, u.model, u.data, ref, max(200, repeats * 10))
    u.data.qpos[:] = state
    print("\n".join(control_lines(stats)))
    if hasattr(u.embodiment, "_problem"):  # the MPC's condensed QP: the tick's fallback, on its own
        emb, cfg = u.embodiment, u.embodiment.control_config
        prob, _ = emb._problem(u.data, cfg, rows=False)
        g = prob.linear_term_at(*ref.knots(0.0, cfg.dt, cfg.horizon))[None]
        build = median_ms(lambda: emb._problem(u.data, cfg, rows=False), 100)
        solve = median_ms(lambda: emb._qp.solve_raw(prob.H[None], g, prob.lb[None], prob.ub[None], slots=[0]), 200)
        print(f"  measured apart, not parts of the step above: the condensed QP its tick falls back on (when "
              f"the stage-wise solve does not finish): linearise + condense {build * 1e3:.0f} us, "
              f"{type(emb._qp).__name__} solve (n = {prob.n}) {solve * 1e3:.0f} us")


# The parts of a control step timed inside the step itself: (attribute path on the embodiment,
# label, the part it is inside of). A part the step does not call is left out.
STEP_PARTS = (("_tick_command", "stage-wise tick + command (one compiled call)", None),
              ("_solve_stages", "stage-wise tick", None),
              ("_solve_condensed", "condensed QP (the stage-wise solve's fallback)", None),
              ("_problem", "linearise + condense", "_solve_condensed"),
              ("_qp.solve_raw", "dense solve", "_solve_condensed"))


def control_step(emb, model, data, ref, steps: int) -> dict:
    """``steps`` calls of ``emb.control`` (after one warm-up): the median and mean step in us,
    and for each part of :data:`STEP_PARTS` it calls, its mean time per step (0 in a step that
    does not call it; timed inside the same steps, its timer wrapped round the instance's
    method, so the parts of a step add up to at most the step; the timers' own cost, well under
    a microsecond a part, is in the step), how many steps called it and its parent part."""
    timers: dict[str, float] = {}
    wrapped = []
    for path, _, _ in STEP_PARTS:
        *owner, name = path.split(".")
        obj = emb
        for o in owner:
            obj = getattr(obj, o, None)
        fn = getattr(obj, name, None)
        if fn is None or not callable(fn):
            continue

        def timed(*a, _fn=fn, _path=path, **kw):
            t0 = time.perf_counter()
            try:
                return _fn(*a, **kw)
            finally:
                timers[_path] = timers.get(_path, 0.0) + time.perf_counter() - t0

        try:
            setattr(obj, name, timed)
        except AttributeError:  # slots: not timed
            continue
        wrapped.append((obj, name))
    try:
        emb.control(model, data, ref, 0.0)  # warm-up
        totals, parts = [], {path: [] for path, _, _ in STEP_PARTS}
        for _ in range(steps):
            timers.clear()
            t0 = time.perf_counter()
            emb.control(model, data, ref, 0.0)
            totals.append(time.perf_counter() - t0)
            for path in parts:
                parts[path].append(timers.get(path))
    finally:
        for obj, name in wrapped:
            delattr(obj, name)
    out = {"steps": steps, "median_us": 1e6 * float(np.median(totals)), "mean_us": 1e6 * float(np.mean(totals)),
           "parts": {}}
    for path, label, parent in STEP_PARTS:
        took = [t for t in parts[path] if t is not None]
        if took:
            out["parts"][path] = {"label": label, "parent": parent, "steps": len(took),
                                  "mean_us": 1e6 * sum(took) / steps}
    return out


def control_lines(stats: dict) -> list[str]:
    """:func:`control_step`'s figures as the benchmark prints them."""
    n = stats["steps"]
    lines = [f"one control step: {stats['median_us']:.0f} us median of {n} (mean {stats['mean_us']:.0f} us; the "
             f"50 Hz budget is {CONTROL_DT * 1e3:.0f} ms)"]
    parts = stats["parts"]
    top = {p: v for p, v in parts.items() if v["parent"] is None}
    if top:
        said = []
        for path, v in top.items():
            inner = [f"{c['label']} {c['mean_us']:.0f} us" for c in parts.values() if c["parent"] == path]
            where = f" in {v['steps']} of {n} steps" if v["steps"] != n else ""
            said.append(f"{v['label']} {v['mean_us']:.0f} us{where}" + (f" ({', '.join(inner)})" if inner else ""))
        rest = stats["mean_us"] - sum(v["mean_us"] for v in top.values())
        lines.append(f"  of which, timed inside the same steps (means per step): {'; '.join(said)}; the rest of "
                     f"the step, outside those parts, {rest:.0f} us")
    return lines


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--embodiments", type=lambda s: s.split(","), default=["UR10e", "UAM"])
    p.add_argument("--repeats", type=int, default=20)
    args = p.parse_args()
    for e in args.embodiments:
        bench(e, args.repeats)


if __name__ == "__main__":
    main()
