"""How large ``L_track``'s gradient is per embodiment, and where EADP's guidance scale is stable.

For each embodiment: start states from DP rollouts (``--seeds`` episodes, the state after each
of ``--at`` DP steps), ``--samples`` samples from one observation with the same noise for DP
and for EADP; the gradient of ``L_track`` with respect to the normalised sample (per-sample
norm: at DP's final samples, and at every guidance step of Algorithm 1), and the mean
tracking cost of EADP's final samples over DP's (geometric mean over start states) for a grid
of lambda, in each guidance mode of ``--modes`` (``refine`` also at lambda 0, its control).
The start states are episodes from ``--seed`` (default 2000, the validation seeds: guidance
is chosen there, never on the leaderboard's). With ``--cost-scale 1 --modes sample,x0`` this
is what ``umiable_bench.baselines.eadp.COST_SCALE`` was chosen from (docs/EADP_NOTES.md);
the clipped modes take cost scale 1, so the lambdas are the paper's::

    python benchmarks/guidance_scale.py --checkpoint runs/PegInHole/policy.pt [--task PegInHole]
        [--embodiments UR10e,UAM,UAMDisturbed] [--seeds 3] [--seed 2000] [--at 1,3] [--samples 8]
        [--modes clipped,refine] [--lambdas 0.5,1,1.5,2,3] [--guided-steps 1] [--cost-scale 1]
        [--gradient exact] [--per-state]
"""
from __future__ import annotations

import argparse
import os
import time
import warnings

os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

import umiable_bench  # noqa: E402,F401
from umiable_bench.baselines.eadp import TrackingGuidance, cost_scale_for, resolve_gradient  # noqa: E402
from umiable_bench.baselines.policy import Policy, load_policy  # noqa: E402

LAMBDAS = (1e-4, 3e-4, 1e-3, 3e-3, 1e-2, 3e-2, 0.1, 0.3, 1.0, 3.0)


def start_states(dp: Policy, task: str, embodiment: str, seeds: int, at: list[int], first: int = 2000):
    """(env copy, observation) after ``at[i]`` DP steps of episodes ``first..first+seeds-1``."""
    import copy

    out = []
    for seed in range(first, first + seeds):
        env = gym.make(f"umiable/{task}-{embodiment}-v0")
        obs, _ = env.reset(seed=seed)
        g = torch.Generator().manual_seed(seed)
        for n in range(max(at) + 1):
            if n in at:
                out.append((copy.deepcopy(env), obs))
            obs, _, term, trunc, _ = env.step(dp.act(obs, env, generator=g))
            if term or trunc:
                break
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--task", default="PegInHole")
    ap.add_argument("--embodiments", default="UR10e,UAM,UAMDisturbed")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--seed", type=int, default=2000, help="first episode (default 2000: validation seeds)")
    ap.add_argument("--at", default="1,3")
    ap.add_argument("--modes", default="clipped,sample,x0,refine")
    ap.add_argument("--guided-steps", type=int, default=1)
    ap.add_argument("--samples", type=int, default=8)
    ap.add_argument("--lambdas", default=",".join(map(str, LAMBDAS)))
    ap.add_argument("--cost-scale", type=float, default=None,
                    help="L_track multiplier (default: the embodiment's, eadp.COST_SCALE; 1 to calibrate)")
    ap.add_argument("--gradient", default="auto", choices=["auto", "exact", "frozen"],
                    help="default auto: frozen on the UR10e, exact elsewhere (as EADP's default)")
    ap.add_argument("--per-state", action="store_true", help="also print each start state's ratios")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    warnings.simplefilter("ignore", RuntimeWarning)
    dp = load_policy(args.task, "dp", checkpoint=args.checkpoint)
    lambdas = [float(x) for x in args.lambdas.split(",")]
    at = [int(x) for x in args.at.split(",")]
    B = args.samples
    for emb in args.embodiments.split(","):
        t0 = time.perf_counter()
        states = start_states(dp, args.task, emb, args.seeds, at, args.seed)
        final_norms, step_norms, dp_costs = [], [], []
        modes = args.modes.split(",")
        grid = {m: ([0.0] if m == "refine" and 0.0 not in lambdas else []) + lambdas for m in modes}
        ratios = {(m, lam): [] for m in modes for lam in grid[m]}
        for si, (env, obs) in enumerate(states):
            batched = {k: np.repeat(np.asarray(v)[None], B, 0) for k, v in obs.items()}
            noise = torch.randn((B, 16, 10), generator=torch.Generator().manual_seed(1000 + si))

            def cost(a):
                with torch.no_grad():
                    # the value: the same in either gradient mode
                    return env.unwrapped.tracking_cost(a.to(torch.float64), gradient="exact").numpy()

            a_dp = dp.sample(batched, [env], rows_per_env=B, initial_noise=noise)
            c_dp = cost(a_dp)
            dp_costs.append(c_dp.mean())
            tg = TrackingGuidance([env], guidance_scale=1.0, rows_per_env=B, cost_scale=args.cost_scale,
                                  gradient=args.gradient)
            _, grad, ok, _ = tg.cost_and_grad(dp.dp.action_normalizer.normalize(a_dp), dp.dp.unnormalize_action)
            final_norms += grad.flatten(1).norm(dim=1)[ok].tolist()
            for mode in modes:
                for lam in grid[mode]:
                    steps = args.guided_steps if mode != "x0" else 1
                    p = Policy(dp.dp, method="eadp", guidance_scale=lam, mode=mode, cost_scale=args.cost_scale,
                               gradient=args.gradient, guided_steps=steps)
                    a = p.sample(batched, [env], rows_per_env=B, initial_noise=noise, record=True,
                                 generator=torch.Generator().manual_seed(2000 + si))
                    ratios[(mode, lam)].append(max(cost(a).mean(), 1e-12) / max(c_dp.mean(), 1e-12))
                    if mode == modes[0] and lam == grid[mode][-1]:
                        for tr in p.last_trace:
                            step_norms += [g for g in tr["grad_norm"] if np.isfinite(g)]
        fn, sn = np.array(final_norms), np.array(step_norms)
        emb_obj = states[0][0].unwrapped.embodiment
        grad_mode = resolve_gradient(args.gradient, emb_obj)
        scales = {m: args.cost_scale if args.cost_scale is not None else cost_scale_for(emb_obj, m, grad_mode)
                  for m in modes}
        print(f"\n{args.task}-{emb}: {len(states)} start states x {B} samples, cost_scale {scales}, "
              f"gradient {args.gradient} ({grad_mode}) ({time.perf_counter() - t0:.0f} s); gradients below are of the scaled cost")
        print(f"  DP mean tracking cost per state: {np.round(dp_costs, 4).tolist()}")
        print(f"  |grad L| (normalised sample), DP's final samples: median {np.median(fn):.3g}, "
              f"10-90% {np.percentile(fn, 10):.3g}-{np.percentile(fn, 90):.3g}, max {fn.max():.3g}")
        print(f"  |grad L| at {modes[0]}'s guidance steps (lambda {grid[modes[0]][-1]:g}): median {np.median(sn):.3g}, "
              f"10-90% {np.percentile(sn, 10):.3g}-{np.percentile(sn, 90):.3g}, max {sn.max():.3g}")
        for mode in modes:
            gm = [float(np.exp(np.mean(np.log(ratios[(mode, lam)])))) for lam in grid[mode]]
            print(f"  {mode:8s} lambda " + "  ".join(f"{lam:>7.3g}" for lam in grid[mode]))
            print(f"  {'':8s} ratio  " + "  ".join(f"{r:7.3f}" for r in gm) + "   (EADP / DP mean cost, geo-mean)")
            if args.per_state:
                for si in range(len(states)):
                    print(f"    state {si}       " + "  ".join(f"{ratios[(mode, lam)][si]:7.3f}" for lam in grid[mode]))


if __name__ == "__main__":
    main()
