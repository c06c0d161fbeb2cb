"""The paper's Fig. 4: 32 samples from one observation, DP beside EADP, on UR10e and UAMDisturbed.

For each embodiment the env is reset with ``--seed`` and driven ``--at`` DP steps (so the
UAM's disturbance is acting), then ``--samples`` actions are drawn from that one observation
with the same noise for DP and for EADP. Each panel draws the samples' tcp paths in the world
frame (x-z side view and x-y top view), coloured by each sample's tracking cost on that
embodiment (one colour scale per embodiment), the current tcp as a black dot. The mean cost
of each panel is in its title and printed.

    python benchmarks/guidance_figure.py --checkpoint runs/PegInHole/policy.pt [--task PegInHole]
        [--embodiments UR10e,UAMDisturbed] [--seed 0] [--at 2] [--samples 32]
        [--guidance-scale 1.5] [--mode clipped] [--gradient auto] [--out runs/guidance_PegInHole.png]
"""
from __future__ import annotations

import argparse
import os
import warnings
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")


def main(argv=None) -> Path:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default=None, help="default: the shipped baselines/checkpoints/<Task>.pt")
    ap.add_argument("--task", default="PegInHole")
    ap.add_argument("--embodiments", default="UR10e,UAMDisturbed")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--at", type=int, default=2, help="DP steps before the observation")
    ap.add_argument("--samples", type=int, default=32)
    ap.add_argument("--guidance-scale", type=float, default=1.5)
    ap.add_argument("--mode", default="clipped", choices=("clipped", "sample", "x0", "refine"))
    ap.add_argument("--gradient", default="auto", choices=("auto", "exact", "frozen"),
                    help="auto: frozen on the UR10e (where exact-gradient guidance has no useful stable "
                         "range, see umiable_bench.baselines.eadp), exact elsewhere")
    ap.add_argument("--out", default=None, help="default: runs/guidance_<Task>.png")
    args = ap.parse_args(argv)

    import gymnasium as gym
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    import torch

    import umiable_bench  # noqa: F401
    from umiable_bench import geometry as geo
    from umiable_bench.baselines.policy import load_policy

    torch.set_num_threads(1)
    warnings.simplefilter("ignore", RuntimeWarning)
    dp = load_policy(args.task, "dp", checkpoint=args.checkpoint)
    embodiments = args.embodiments.split(",")
    B = args.samples
    fig, axes = plt.subplots(len(embodiments), 4, figsize=(18, 4.8 * len(embodiments)), squeeze=False,
                             layout="constrained")
    for row, emb in enumerate(embodiments):
        env = gym.make(f"umiable/{args.task}-{emb}-v0")
        obs, _ = env.reset(seed=args.seed)
        g = torch.Generator().manual_seed(args.seed)
        for _ in range(args.at):
            obs, _, term, trunc, _ = env.step(dp.act(obs, env, generator=g))
            if term or trunc:
                raise SystemExit(f"{emb}: the episode ended within --at {args.at} steps; take fewer")
        batched = {k: np.repeat(np.asarray(v)[None], B, 0) for k, v in obs.items()}
        noise = torch.randn((B, 16, 10), generator=torch.Generator().manual_seed(args.seed + 1))
        T_now = env.unwrapped.embodiment.ee_pose(env.unwrapped.data)
        gradient = args.gradient if args.gradient != "auto" else ("frozen" if emb == "UR10e" else "exact")
        eadp = load_policy(args.task, "eadp", guidance_scale=args.guidance_scale, gradient=gradient,
                           checkpoint=args.checkpoint, mode=args.mode)
        results = {}
        for name, pol in (("DP", dp), (f"EADP (lambda {args.guidance_scale:g}, {args.mode}, {gradient})", eadp)):
            a = pol.sample(batched, [env], rows_per_env=B, initial_noise=noise).to(torch.float64)
            with torch.no_grad():
                cost = env.unwrapped.tracking_cost(a).numpy()
            T = T_now @ geo.vec9_to_pose(a[..., :9].numpy())
            results[name] = (T[..., :3, 3], cost)
        all_costs = np.concatenate([c for _, c in results.values()])
        norm = matplotlib.colors.Normalize(vmin=float(all_costs.min()), vmax=float(np.percentile(all_costs, 95)))
        cmap = matplotlib.colormaps["viridis"]
        for col, (name, (p, cost)) in enumerate(results.items()):
            for view, (i, j, lab) in enumerate(((0, 2, "x-z (side)"), (0, 1, "x-y (top)"))):
                ax = axes[row, 2 * col + view]
                for b in np.argsort(-cost):
                    ax.plot(p[b, :, i], p[b, :, j], color=cmap(norm(cost[b])), lw=1.0, alpha=0.85)
                ax.plot(T_now[i, 3], T_now[j, 3], "ko", ms=5)
                # the same limits for DP and EADP, so the panels compare
                pts = np.concatenate([q.reshape(-1, 3) for q, _ in results.values()] + [T_now[None, :3, 3]])
                lo, hi = pts.min(0), pts.max(0)
                half = 0.55 * max(hi[i] - lo[i], hi[j] - lo[j], 0.02)
                mid = 0.5 * (lo + hi)
                ax.set_xlim(mid[i] - half, mid[i] + half)
                ax.set_ylim(mid[j] - half, mid[j] + half)
                ax.set_aspect("equal")
                ax.set_xlabel("xyz"[i] + " (m)")
                ax.set_ylabel("xyz"[j] + " (m)")
                ax.set_title(f"{emb}: {name}\n{lab}, mean L_track {cost.mean():.4g}", fontsize=9)
            print(f"{args.task}-{emb} seed {args.seed} after {args.at} steps, {name}: mean tracking cost "
                  f"{cost.mean():.5g} (median {np.median(cost):.5g}) over {B} samples")
        fig.colorbar(matplotlib.cm.ScalarMappable(norm=norm, cmap=cmap), ax=list(axes[row]), shrink=0.8,
                     label=f"{emb} tracking cost")
    fig.suptitle(f"{args.task}: {B} samples from one observation, DP beside EADP (same noise)")
    out = Path(args.out or f"runs/guidance_{args.task}.png")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    print(f"saved {out}")
    return out


if __name__ == "__main__":
    main()
