"""Does EADP's gradient pull a chunk anchored on the commanded path back toward the robot?

Under the commanded anchor a chunk starts at the pose the last chunk commanded for now, up to
the cap away from the measured tcp. ``tracking_cost`` re-expresses the chunk from the measured
tcp (the embodiment's controller starts there), so the offset between the tcp and the chunk's
start is a tracking error in the cost, and a gradient step that lowers the cost may move the
chunk toward the tcp, undoing the anchor. Measured here: DP episodes under the commanded
anchor on validation seeds; at states along them, ``--samples`` DP and EADP samples from the
same noise; per state the anchor's offset from the tcp and the mean displacement of EADP's
executed waypoints from DP's, along the direction from the anchor to the tcp (positive: pulled
toward the robot) and across it, with the predicted costs::

    python benchmarks/anchor_guidance.py [--embodiments UAM,UAMDisturbed] [--task PegInHole]
        [--seeds 3] [--at 2,4,6] [--samples 8] [--lambda 1.5]
"""
from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402


def _world(actions: np.ndarray, T: np.ndarray) -> np.ndarray:
    """The executed waypoints' world positions ``(B, 8, 3)`` of actions relative to ``T``."""
    return actions[:, :8, :3] @ T[:3, :3].T + T[:3, 3]


def main(argv: list[str] | None = None) -> int:
    import umiable_bench  # noqa: F401
    from umiable_bench.baselines.policy import load_policy
    from umiable_bench.env import UmiEnv
    from umiable_bench.leaderboard.validate import VALIDATION_SEEDS

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--embodiments", default="UAM,UAMDisturbed")
    ap.add_argument("--task", default="PegInHole")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--at", default="2,4,6", help="the DP steps after which a state is probed")
    ap.add_argument("--samples", type=int, default=8)
    ap.add_argument("--lambda", dest="lam", type=float, default=1.5)
    ap.add_argument("--cap", type=float, default=None, help="the anchor's cap (m; default the env's)")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    at = sorted(int(x) for x in a.at.split(","))
    dp, ea = load_policy(a.task, "dp"), load_policy(a.task, "eadp", a.lam)
    kw = {"anchor": "commanded", **({"anchor_cap": a.cap} if a.cap else {})}
    print(f"{a.task}, commanded anchor, validation seeds from {VALIDATION_SEEDS.start}, {a.samples} samples a state, "
          f"lambda {a.lam}: mm; along = toward the tcp from the anchor")
    print(f"{'embodiment':<13} {'seed':>5} {'step':>4} {'offset':>7} {'along':>7} {'across':>7} {'cost DP':>9} "
          f"{'cost EADP':>9}")
    for emb in a.embodiments.split(","):
        rows = []
        for seed in range(VALIDATION_SEEDS.start, VALIDATION_SEEDS.start + a.seeds):
            env = UmiEnv(a.task, emb, **kw)
            obs, _ = env.reset(seed=seed)
            g = torch.Generator().manual_seed(seed)
            for step in range(1, at[-1] + 1):
                obs, _, term, trunc, _ = env.step(dp.act(obs, env, generator=g))
                if term or trunc:
                    break
                if step not in at:
                    continue
                batched = {k: np.repeat(np.asarray(v)[None], a.samples, 0) for k, v in obs.items()}
                noise = torch.randn((a.samples, 16, 10), generator=torch.Generator().manual_seed(seed * 100 + step))
                x_dp = dp.sample(batched, [env], rows_per_env=a.samples, initial_noise=noise).double()
                x_ea = ea.sample(batched, [env], rows_per_env=a.samples, initial_noise=noise).double()
                T_a, T_m = env.anchor_pose(), env.embodiment.ee_pose(env.data)
                off = T_m[:3, 3] - T_a[:3, 3]
                n = float(np.linalg.norm(off))
                u = off / n if n > 0 else np.zeros(3)
                d = (_world(x_ea.numpy(), T_a) - _world(x_dp.numpy(), T_a)).mean(axis=(0, 1))
                along = float(d @ u)
                across = float(np.linalg.norm(d - along * u))
                with torch.no_grad():
                    c_dp, c_ea = env.tracking_cost(x_dp).mean().item(), env.tracking_cost(x_ea).mean().item()
                rows.append((n, along, across, c_dp, c_ea))
                print(f"{emb:<13} {seed:>5} {step:>4} {1000 * n:7.1f} {1000 * along:7.2f} {1000 * across:7.2f} "
                      f"{c_dp:9.4f} {c_ea:9.4f}")
        if rows:
            r = np.array(rows)
            print(f"{emb:<13} {'mean':>5} {'':>4} {1000 * r[:, 0].mean():7.1f} {1000 * r[:, 1].mean():7.2f} "
                  f"{1000 * r[:, 2].mean():7.2f} {r[:, 3].mean():9.4f} {r[:, 4].mean():9.4f}  "
                  f"(pulled back: {100 * r[:, 1].sum() / max(r[:, 0].sum(), 1e-12):.0f}% of the offset)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
