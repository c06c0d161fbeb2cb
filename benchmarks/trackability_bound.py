"""What trackability can buy a sampler: DP against the cost-ranked sampler and its privileged
bound, in closed loop.

Every step each agent but DP draws ``--samples`` DP samples (the same network call, the same
noise for the same seed) and executes one:

- ``dp``: DP itself (one sample);
- ``ranked``: the one the env's tracking cost predicts cheapest (the ``dp_ranked`` agent);
- ``privileged``: the one with the lowest realized mean tcp error, each candidate executed
  for one step from a deep copy of the env. It is privileged, not an agent: the copies know
  the coming disturbance and the simulator's state. It bounds what choosing among DP's
  samples by how well the robot tracks them can buy.

Per agent: successes, the mean of the episodes' tcp tracking error, and for the two samplers
the share of the privileged pick's gain over DP that the ranked one takes::

    python benchmarks/trackability_bound.py [--task PegInHole] [--embodiment UAMDisturbed]
        [--anchor measured] [--episodes 10] [--seed 1000] [--samples 8]

The privileged pick runs ``--samples`` extra env steps per step (about 10x DP's time on the
UAMs).
"""
from __future__ import annotations

import argparse
import copy
import time

import numpy as np


def _privileged_agent(samples: int):
    from umiable_bench.baselines.policy import RankedAgent

    class PrivilegedPick(RankedAgent):
        name = "privileged"

        def scores(self, env, candidates):
            out = np.empty(len(candidates))
            for i, a in enumerate(candidates):
                twin = copy.deepcopy(env)
                out[i] = twin.step(a)[-1]["tracking_error"]
            return out

    return PrivilegedPick(samples=samples)


def main(argv: list[str] | None = None) -> int:
    from umiable_bench.anchor import ANCHORS

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="PegInHole")
    ap.add_argument("--embodiment", default="UAMDisturbed")
    ap.add_argument("--anchor", default="measured", choices=ANCHORS)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--samples", type=int, default=8)
    ap.add_argument("--max-steps", type=int, default=None, help="cap each episode (a quick look)")
    a = ap.parse_args(argv)
    if a.episodes < 1:
        ap.error(f"--episodes must be at least 1, got {a.episodes}")
    if a.samples < 2:
        ap.error(f"--samples must be at least 2 (a choice among samples), got {a.samples}")
    import gymnasium as gym

    import umiable_bench  # noqa: F401
    from umiable_bench.agent import make_agent, run_episode
    env = gym.make(f"umiable/{a.task}-{a.embodiment}-v0", anchor=a.anchor)
    agents = {"dp": make_agent("dp"), "ranked": make_agent("dp_ranked", samples=a.samples),
              "privileged": _privileged_agent(a.samples)}
    print(f"{a.task}-{a.embodiment}, {a.anchor} anchor, seeds {a.seed}-{a.seed + a.episodes - 1}, "
          f"{a.samples} samples a step")
    res = {}
    for name, agent in agents.items():
        t0 = time.perf_counter()
        eps = [run_episode(env, agent, a.seed + i, max_steps=a.max_steps) for i in range(a.episodes)]
        ok = sum(bool(e.success) for e in eps)
        err = float(np.mean([e.tracking_error_mean for e in eps]))
        res[name] = (ok, err)
        print(f"{name:<11} {ok:>3}/{a.episodes}  mean tcp error {1000 * err:6.1f} mm  "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)
    gain = res["privileged"][0] - res["dp"][0]
    took = "-" if gain <= 0 else f"{(res['ranked'][0] - res['dp'][0]) / gain:.2f}"
    print(f"the ranked sampler's share of the privileged pick's gain in successes: {took}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
