"""How much of EADP's gradient is the cost's give-way to the robot's own wrench estimate.

Along DP episodes on a pair (default PegInHole-UAMDisturbed, validation seeds), at each
probed state one DP sample's tracking-cost gradient is taken twice per gradient mode: with
the wrench estimate the robot holds, and with it set to zero (then restored). Printed per
state and mode: the norm of the difference in the position columns over the norm of the
gradient's own, and how alike the difference's direction is over the 16 waypoints (the norm
of the mean of its unit vectors: 1 when every waypoint is moved the same way).

Why: with the frozen gradient the cost's plan is held fixed, so the give-way added to the
predicted tcp enters the gradient as a pull of every waypoint toward where the wrench pushes
the tcp; the exact gradient lets the plan follow the reference.

    python benchmarks/giveway_gradient.py --seeds 2000,2001,2002 --steps 3,4,5
"""
from __future__ import annotations

import argparse

import numpy as np


def _ints(text: str) -> list[int]:
    try:
        out = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not out or min(out) < 0:
        raise argparse.ArgumentTypeError(f"expected non-negative integers, got {text!r}")
    return out


def probe(env, action: np.ndarray) -> dict[str, tuple[float, float]]:
    """For each gradient mode: (|gradient with the estimate - without| / |gradient|, the
    alignment of that difference over the waypoints), position columns only."""
    u = env.unwrapped
    emb, x = u.embodiment, action[None].astype(np.float64)
    with_est = {m: emb.tracking_cost_grad(u.model, u.data, x, m)[1][0] for m in ("exact", "frozen")}
    kept = emb.observer.estimate.copy()
    try:
        emb.observer.estimate = np.zeros(6)
        without = {m: emb.tracking_cost_grad(u.model, u.data, x, m)[1][0] for m in ("exact", "frozen")}
    finally:
        emb.observer.estimate = kept
    out = {}
    for m in ("exact", "frozen"):
        dg = (with_est[m] - without[m])[:, :3]
        share = float(np.linalg.norm(dg) / max(np.linalg.norm(with_est[m][:, :3]), 1e-30))
        unit = dg / np.maximum(np.linalg.norm(dg, axis=1, keepdims=True), 1e-30)
        out[m] = (share, float(np.linalg.norm(unit.mean(axis=0))))
    return out


def main(argv: list[str] | None = None) -> int:
    import gymnasium as gym

    import umiable_bench  # noqa: F401  (registers the envs)
    from umiable_bench.agent import _Episode, make_agent

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="PegInHole")
    p.add_argument("--embodiment", default="UAMDisturbed", choices=["UAM", "UAMDisturbed"])
    p.add_argument("--seeds", type=_ints, default=[2000, 2001, 2002])
    p.add_argument("--steps", type=_ints, default=[3, 4, 5], help="the policy steps probed in each episode")
    a = p.parse_args(argv)
    env = gym.make(f"umiable/{a.task}-{a.embodiment}-v0")
    agent = make_agent("dp")
    rows = []
    for seed in a.seeds:
        ep = _Episode(env, agent, seed, record=False, max_steps=None, time_limit=None)
        for k in range(max(a.steps) + 1):
            action = agent.act(ep.obs, env)
            if k in a.steps:
                r = probe(env, action)
                force = float(np.linalg.norm(env.unwrapped.embodiment.observer.estimate[:3]))
                rows.append(r)
                print(f"seed {seed} step {k}: |estimated force| {force:.1f} N; "
                      + "; ".join(f"{m}: share {s:.2f}, alignment {al:.2f}" for m, (s, al) in r.items()), flush=True)
            if ep.done:
                break
            ep.step(action, 0.0)
    for m in ("exact", "frozen"):
        s = np.array([r[m] for r in rows])
        print(f"{m}: share of the gradient median {np.median(s[:, 0]):.2f} (range {s[:, 0].min():.2f}-{s[:, 0].max():.2f}), "
              f"alignment median {np.median(s[:, 1]):.2f} ({len(s)} states)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
