"""DP and EADP latency per policy call, per embodiment, measured in one run on one torch thread.

For each embodiment: ``act`` at batch 1 and ``act_batch`` over ``--batch`` envs (one network
call; EADP costs each row with its own env's ``tracking_cost``), DP and EADP calls
interleaved so that both see the same machine load; the median of ``--repeats`` calls
(after one warm-up call), and the ratio EADP / DP of the medians. The observations are the
envs' states after ``--at`` DP steps (episode seeds 0, 1, ...).

Then the network alone, one evaluation at batch 1 and ``--batch``, interleaved: the sampler's
(the compiled inference export of the module, ``CompiledUnet``) against torch's module itself
under ``no_grad``, under ``inference_mode``, and traced and frozen (``torch.jit.trace`` then
``torch.jit.freeze``, the fastest torch gives on the CPU here), each one's time and the
export's speed-up over it. The export is kept while torch's best is more than 2x slower.

Goals: EADP on UAMDisturbed within 3x of DP and under 250 ms per call; DP at batch 1 within
20 ms and EADP / DP within 2 on UAMDisturbed.

    python benchmarks/inference.py [--checkpoint runs/PegInHole/policy.pt] [--task PegInHole]
        [--embodiments Oracle,UR10e,UAM,UAMDisturbed] [--batch 8] [--repeats 10]
        [--guidance-scale 1.5] [--mode clipped] [--gradient exact]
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
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    warnings.simplefilter("ignore", RuntimeWarning)

    dp = load_policy(args.task, "dp", checkpoint=args.checkpoint)
    eadp = load_policy(args.task, "eadp", guidance_scale=args.guidance_scale, gradient=args.gradient,
                       checkpoint=args.checkpoint, mode=args.mode)
    print(f"{args.task}, {dp.source}: U-Net {dp.dp.config.down_dims}, {dp.dp.n_parameters / 1e6:.2f} M parameters, "
          f"{dp.dp.config.num_inference_steps} DDIM steps; EADP lambda {args.guidance_scale}, mode {args.mode}, "
          f"gradient {args.gradient}; torch threads {torch.get_num_threads()}; median of {args.repeats} calls")
    print(f"{'embodiment':14s} {'batch':>5s} {'DP ms':>9s} {'EADP ms':>9s} {'EADP/DP':>8s}")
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
            t = {name: [] for name in calls}
            for f in calls.values():  # warm-up (lazy imports, solver set-up, numba)
                f()
            for _ in range(args.repeats):  # interleaved: both see the same load
                for name, f in calls.items():
                    t[name] += _time(f, 1)
            d_ms, e_ms = (1e3 * statistics.median(t[k]) for k in ("dp", "eadp"))
            rows.append((emb, batch, d_ms, e_ms))
            print(f"{emb:14s} {batch:5d} {d_ms:9.1f} {e_ms:9.1f} {e_ms / d_ms:8.2f}", flush=True)
    for emb, batch, d_ms, e_ms in rows:
        if emb == "UAMDisturbed" and batch == 1:
            ok = e_ms < GOAL_MS and e_ms / d_ms < GOAL_RATIO
            print(f"goal (EADP on UAMDisturbed < {GOAL_MS:.0f} ms and < {GOAL_RATIO:g}x DP per call): "
                  f"{'met' if ok else 'NOT met'} ({e_ms:.0f} ms, {e_ms / d_ms:.2f}x)")
            ok = d_ms <= GOAL_DP_MS and e_ms / d_ms <= GOAL_FAST_RATIO
            print(f"goal (DP <= {GOAL_DP_MS:.0f} ms at batch 1, EADP / DP <= {GOAL_FAST_RATIO:g} on "
                  f"UAMDisturbed): {'met' if ok else 'NOT met'} ({d_ms:.1f} ms, {e_ms / d_ms:.2f}x)")
    print(f"guidance steps skipped (non-finite gradient / error): {eadp.stats.skipped_nonfinite} / "
          f"{eadp.stats.skipped_error} of {eadp.stats.steps + eadp.stats.skipped}")
    network_table(dp.dp, sorted({1, args.batch}), args.repeats)


class _AtStep(torch.nn.Module):
    """The network at one diffusion step, as a module of the sample and the condition (what
    ``torch.jit.trace`` and ``freeze`` take)."""

    def __init__(self, unet, t) -> None:
        super().__init__()
        self.unet, self.t = unet, t

    def forward(self, x, cond):
        return self.unet(x, self.t, global_cond=cond)


def network_table(dp, batches, repeats: int) -> None:
    """One network evaluation: the sampler's export against torch's module three ways."""
    unet = dp.unet.eval()
    export = dp.denoiser()
    frozen_params = [p.requires_grad for p in unet.parameters()]
    print(f"\nthe network alone ({type(export).__name__} against the torch module), ms per evaluation, "
          f"median of {max(repeats, 5) * 3}:")
    print(f"{'batch':>5s} {'export':>8s} {'no_grad':>8s} {'inference':>10s} {'jit frozen':>11s} {'best torch / export':>20s}")
    for p in unet.parameters():
        p.requires_grad_(False)  # (a traced module keeps no graph of its weights)
    try:
        for batch in batches:
            x = torch.randn(batch, dp.config.horizon, dp.config.action_dim)
            cond = torch.randn(batch, unet.global_cond_dim)
            t = torch.tensor(25)
            with torch.no_grad(), warnings.catch_warnings():
                warnings.simplefilter("ignore")  # the tracer's notes on the module's shape checks
                traced = torch.jit.freeze(torch.jit.trace(_AtStep(unet, t).eval(), (x, cond), check_trace=False))

            def no_grad():
                with torch.no_grad():
                    unet(x, t, global_cond=cond)

            def inference():
                with torch.inference_mode():
                    unet(x, t, global_cond=cond)

            def jit():
                with torch.inference_mode():
                    traced(x, cond)

            fns = {"export": lambda: export(x, t, cond), "no_grad": no_grad, "inference": inference, "jit": jit}
            times = {k: [] for k in fns}
            for f in fns.values():
                f()
            for _ in range(max(repeats, 5) * 3):
                for k, f in fns.items():
                    times[k] += _time(f, 1)
            med = {k: 1e3 * statistics.median(v) for k, v in times.items()}
            best = min(med["no_grad"], med["inference"], med["jit"])
            print(f"{batch:5d} {med['export']:8.2f} {med['no_grad']:8.2f} {med['inference']:10.2f} "
                  f"{med['jit']:11.2f} {best / med['export']:19.2f}x", flush=True)
    finally:
        for p, r in zip(unet.parameters(), frozen_params):
            p.requires_grad_(r)


if __name__ == "__main__":
    main()
