"""How closely the UAM's tracking cost on cheaper grids follows the full one, over the same
1.6 s horizon.

* fine: 16 knots at 0.1 s (one per waypoint), an input per knot: a 160-variable QP;
* blocked (the default): the same 16 knots, each input held for two: 80 variables, and the
  cost still sees every waypoint;
* coarse: 8 knots at 0.2 s: 80 variables, the cost sees every other waypoint only.

For a few start states (PegInHole and PickAndPlace resets, hovering) and a batch of random
action trajectories (slow to fast), the costs and their exact gradients are computed; the
script prints, against the fine grid, the Pearson and Spearman correlations of the costs,
the median cost ratio, the median cosine similarity of the gradients, and the times.

    python benchmarks/cost_grid.py [--batch 64]
"""
from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

import umiable_bench  # noqa: E402,F401
from umiable_bench import geometry as geo  # noqa: E402
from umiable_bench.embodiments.uam.mpc import MPCConfig  # noqa: E402

torch.set_num_threads(1)
FINE = MPCConfig(horizon=16, dt=0.1)
GRIDS = {"blocked": MPCConfig(horizon=16, dt=0.1, input_block=2), "coarse": MPCConfig(horizon=8, dt=0.2)}


def actions(B: int, rng: np.random.Generator) -> torch.Tensor:
    a = np.zeros((B, 16, 10))
    for b in range(B):
        speed = rng.uniform(0.05, 1.5)
        v = rng.normal(size=3)
        v *= speed / np.linalg.norm(v)
        w = rng.normal(size=3) * rng.uniform(0.0, 1.0)
        curve = rng.normal(size=3) * 0.3
        for k in range(16):
            t = 0.1 * (k + 1)
            a[b, k, :9] = geo.pose_to_vec9(geo.make_pose(v * t + curve * t * t, geo.so3_exp(w * t)))
            a[b, k, 9] = 0.04
    return torch.tensor(a)


def rank(x: np.ndarray) -> np.ndarray:
    r = np.empty(len(x))
    r[np.argsort(x)] = np.arange(len(x))
    return r


def cost_and_grad(emb, model, data, A, config):
    emb.cost_config = config
    x = A.clone().requires_grad_(True)
    t0 = time.perf_counter()
    c = emb.tracking_cost(model, data, x, gradient="exact")
    (g,) = torch.autograd.grad(c.sum(), x)
    return c.detach().numpy(), g.numpy().reshape(len(A), -1), time.perf_counter() - t0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, default=64)
    args = p.parse_args()
    rng = np.random.default_rng(0)
    print(f"{'state':<22} {'grid':<8} {'pearson':>8} {'spearman':>9} {'cost/fine':>10} {'grad cos':>9} "
          f"{'time':>8} {'fine':>8}")
    for task, seed in (("PegInHole", 0), ("PickAndPlace", 1), ("PickAndPlace", 2)):
        env = gym.make(f"umiable/{task}-UAM-v0")
        env.reset(seed=seed)
        u = env.unwrapped
        emb = u.embodiment
        A = actions(args.batch, rng)
        cost_and_grad(emb, u.model, u.data, A[:2], FINE)  # warm-up
        c_f, g_f, t_f = cost_and_grad(emb, u.model, u.data, A, FINE)
        for name, cfg in GRIDS.items():
            cost_and_grad(emb, u.model, u.data, A[:2], cfg)
            c, g, t = cost_and_grad(emb, u.model, u.data, A, cfg)
            pear = np.corrcoef(c, c_f)[0, 1]
            spear = np.corrcoef(rank(c), rank(c_f))[0, 1]
            cos = np.sum(g * g_f, 1) / (np.linalg.norm(g, axis=1) * np.linalg.norm(g_f, axis=1) + 1e-300)
            print(f"{task + ' seed ' + str(seed):<22} {name:<8} {pear:>8.4f} {spear:>9.4f} "
                  f"{np.median(c / c_f):>10.3f} {np.median(cos):>9.3f} {1e3 * t:>6.1f}ms {1e3 * t_f:>6.1f}ms")
        env.close()


if __name__ == "__main__":
    main()
