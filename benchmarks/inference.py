"""DP and EADP latency per policy call, per embodiment, measured in one run on one torch thread.

For each embodiment: ``act`` at batch 1 and ``act_batch`` over ``--batch`` envs (one network
call; EADP costs each row with its own env's ``tracking_cost``), DP and EADP calls
interleaved so that both see the same machine load; the median of ``--repeats`` calls
(after one warm-up call), and the ratio EADP / DP of the medians. The observations are the
envs' states after ``--at`` DP steps (episode seeds 0, 1, ...).

Each call is timed with every network evaluation named in ``--inference`` (``compiled``: the
sampler's compiled U-Net, the default; ``torch``: the module itself, the baseline), in the
same run, interleaved, with the speed-up of each against ``torch``.

Goals: EADP on UAMDisturbed within 3x of DP and under 250 ms per call; DP at batch 1 within
20 ms and EADP / DP within 2 on UAMDisturbed.

    python benchmarks/inference.py [--checkpoint runs/PegInHole/policy.pt] [--task PegInHole]
        [--embodiments Oracle,UR10e,UAM,UAMDisturbed] [--batch 8] [--repeats 10]
        [--guidance-scale 1.5] [--mode clipped] [--gradient exact] [--inference compiled,torch]
"""
from __future__ import annotations

import argparse
import os
import statistics
import time
import warnings

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

import umiable_bench  # noqa: E402,F401
from umiable_bench.baselines.policy import load_policy  # noqa: E402

GOAL_MS, GOAL_RATIO = 250.0, 3.0
GOAL_DP_MS, GOAL_FAST_RATIO = 20.0, 2.0


def _envs(task: str, embodiment: str, n: int, dp, at: int):
    envs, obs = [], []
    for seed in range(n):
        env = gym.make(f"umiable/{task}-{embodiment}-v0")
        o, _ = env.reset(seed=seed)
        g = torch.Generator().manual_seed(seed)
        for _ in range(at):
            o, _, term, trunc, _ = env.step(dp.act(o, env, generator=g))
            if term or trunc:
                o, _ = env.reset(seed=seed)
                break
        envs.append(env)
        obs.append(o)
    return envs, obs


def _time(fn, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default=None, help="default: the shipped baselines/checkpoints/<Task>.pt")
    ap.add_argument("--task", default="PegInHole")
    ap.add_argument("--embodiments", default="Oracle,UR10e,UAM,UAMDisturbed")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--at", type=int, default=2, help="DP steps taken before the timed observations")
    ap.add_argument("--guidance-scale", type=float, default=1.5)
    ap.add_argument("--mode", default="clipped", choices=("clipped", "sample", "x0", "refine"))
    ap.add_argument("--gradient", default="exact", choices=("exact", "frozen"))
    ap.add_argument("--inference", default="compiled,torch",
                    help="network evaluations to time, comma-separated: compiled, torch (default both)")
    args = ap.parse_args(argv)
    inferences = args.inference.split(",")
    bad = [m for m in inferences if m not in ("compiled", "torch")]
    if bad:
        ap.error(f"--inference {bad[0]!r} is not one of compiled, torch")
    torch.set_num_threads(1)
    warnings.simplefilter("ignore", RuntimeWarning)

    dp = load_policy(args.task, "dp", checkpoint=args.checkpoint)
    eadp = load_policy(args.task, "eadp", guidance_scale=args.guidance_scale, gradient=args.gradient,
                       checkpoint=args.checkpoint, mode=args.mode)
    print(f"{args.task}, {dp.source}: U-Net {dp.dp.config.down_dims}, {dp.dp.n_parameters / 1e6:.2f} M parameters, "
          f"{dp.dp.config.num_inference_steps} DDIM steps; EADP lambda {args.guidance_scale}, mode {args.mode}, "
          f"gradient {args.gradient}; torch threads {torch.get_num_threads()}; median of {args.repeats} calls")
    print(f"{'embodiment':14s} {'batch':>5s} {'network':>9s} {'DP ms':>9s} {'EADP ms':>9s} {'EADP/DP':>8s}"
          f" {'DP x torch':>10s} {'EADP x torch':>12s}")
    rows = []
    for emb in args.embodiments.split(","):
        envs, obs = _envs(args.task, emb, args.batch, dp, args.at)
        gen = torch.Generator().manual_seed(0)
        for batch in sorted({1, args.batch}):
            if batch == 1:
                calls = {"dp": lambda: dp.act(obs[0], envs[0], generator=gen),
                         "eadp": lambda: eadp.act(obs[0], envs[0], generator=gen)}
            else:
                calls = {"dp": lambda: dp.act_batch(obs[:batch], envs[:batch], generator=gen),
                         "eadp": lambda: eadp.act_batch(obs[:batch], envs[:batch], generator=gen)}
            t = {(m, name): [] for m in inferences for name in calls}
            for m in inferences:  # warm-up (lazy imports, solver set-up, numba)
                _set_inference(dp, eadp, m)
                for f in calls.values():
                    f()
            for _ in range(args.repeats):  # interleaved: all see the same load
                for m in inferences:
                    _set_inference(dp, eadp, m)
                    for name, f in calls.items():
                        t[m, name] += _time(f, 1)
            med = {k: 1e3 * statistics.median(v) for k, v in t.items()}
            for m in inferences:
                d_ms, e_ms = med[m, "dp"], med[m, "eadp"]
                rows.append((emb, batch, m, d_ms, e_ms))
                vs = (f" {med['torch', 'dp'] / d_ms:10.2f} {med['torch', 'eadp'] / e_ms:12.2f}"
                      if "torch" in inferences else "")
                print(f"{emb:14s} {batch:5d} {m:>9s} {d_ms:9.1f} {e_ms:9.1f} {e_ms / d_ms:8.2f}{vs}", flush=True)
    for emb, batch, m, d_ms, e_ms in rows:
        if emb == "UAMDisturbed" and batch == 1:
            ok = e_ms < GOAL_MS and e_ms / d_ms < GOAL_RATIO
            print(f"{m}: goal (EADP on UAMDisturbed < {GOAL_MS:.0f} ms and < {GOAL_RATIO:g}x DP per call): "
                  f"{'met' if ok else 'NOT met'} ({e_ms:.0f} ms, {e_ms / d_ms:.2f}x)")
            ok = d_ms <= GOAL_DP_MS and e_ms / d_ms <= GOAL_FAST_RATIO
            print(f"{m}: goal (DP <= {GOAL_DP_MS:.0f} ms at batch 1, EADP / DP <= {GOAL_FAST_RATIO:g} on "
                  f"UAMDisturbed): {'met' if ok else 'NOT met'} ({d_ms:.1f} ms, {e_ms / d_ms:.2f}x)")
    print(f"guidance steps skipped (non-finite gradient / error): {eadp.stats.skipped_nonfinite} / "
          f"{eadp.stats.skipped_error} of {eadp.stats.steps + eadp.stats.skipped}")


def _set_inference(dp, eadp, mode: str) -> None:
    for agent in (dp, eadp):
        agent.dp.inference = mode


if __name__ == "__main__":
    main()
