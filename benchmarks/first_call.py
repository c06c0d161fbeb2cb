"""What the compiled code costs a worker once: its first calls with numba's cache empty (the
kernels compile) and full (they load), in the same run.

Each figure is one fresh interpreter with ``NUMBA_CACHE_DIR`` set to a folder of this run:
``cold`` starts it empty, ``warm`` runs again on what ``cold`` left there. Timed inside the
child: making an env and its reset, the first env step under a held action (the controller's
kernels), and the first DP call at batch 1 (the sampler's U-Net). The per-episode figures of
the other benchmarks leave these out (their warm-up calls pay them), as a leaderboard worker
pays them once.

    python benchmarks/first_call.py [--embodiments UR10e,UAM] [--task PegInHole]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

CHILD = r"""
import json, sys, time
t0 = time.perf_counter()
import gymnasium as gym, numpy as np, torch
import umiable_bench
from umiable_bench.baselines import load_policy
torch.set_num_threads(1)
task, emb = sys.argv[1], sys.argv[2]
t1 = time.perf_counter()
env = gym.make(f"umiable/{task}-{emb}-v0")
obs, _ = env.reset(seed=2000)
t2 = time.perf_counter()
u = env.unwrapped
a = np.zeros((16, 10), np.float32); a[:, 3] = 1; a[:, 7] = 1; a[:, 9] = u.gripper.width(u.data)
env.step(a)
t3 = time.perf_counter()
dp = load_policy(task, "dp")
t4 = time.perf_counter()
dp.act(obs, env, generator=torch.Generator().manual_seed(0))
t5 = time.perf_counter()
dp.act(obs, env, generator=torch.Generator().manual_seed(1))
t6 = time.perf_counter()
print(json.dumps({"imports": t1 - t0, "make+reset": t2 - t1, "first step": t3 - t2,
                  "first DP call": t5 - t4, "second DP call": t6 - t5}))
"""


def run(task: str, emb: str, cache: str) -> dict[str, float]:
    env = {**os.environ, "NUMBA_CACHE_DIR": cache, "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", CHILD, task, emb], env=env, capture_output=True, text=True)
    if out.returncode:
        raise SystemExit(out.stderr[-3000:])
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="PegInHole")
    ap.add_argument("--embodiments", default="UR10e,UAM")
    args = ap.parse_args(argv)
    cols = ("imports", "make+reset", "first step", "first DP call", "second DP call")
    print(f"{'embodiment':12s} {'cache':5s} " + " ".join(f"{c:>14s}" for c in cols) + "   (s)")
    for emb in args.embodiments.split(","):
        with tempfile.TemporaryDirectory() as cache:
            for state in ("cold", "warm"):
                r = run(args.task, emb, cache)
                print(f"{emb:12s} {state:5s} " + " ".join(f"{r[c]:14.2f}" for c in cols), flush=True)


if __name__ == "__main__":
    main()
