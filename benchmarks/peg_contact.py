"""Where the peg first reaches the block's top in PegInHole, per agent and embodiment: how far
(max of |x|, |y|) the peg tip is from the hole's centre at that moment, and whether the
episode succeeds. The hole leaves 5 mm each side. It explains the UAM's losses under DP
(leaderboard/published/discussion.md): the policy arrives off the hole and pushes down.

    python benchmarks/peg_contact.py [--agents dp,replay] [--embodiment UAM] [--seed 1000] [--episodes 8]

The moment is the first 500 Hz physics step at which the tip is within 2 mm of the block's
top surface and over the block (within its half-width plus 5 mm).
"""
from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

import umiable_bench  # noqa: E402
from umiable_bench.agent import make_agent, run_episode  # noqa: E402
from umiable_bench.tasks.peg_in_hole import BLOCK_HALF_WIDTH  # noqa: E402


def first_contact(env, agent, seed: int) -> tuple[bool, float | None, float | None]:
    """(success, time, offset in m) of one episode (:func:`run_episode`, as the leaderboard runs
    it); time and offset None if it never gets there."""
    u = env.unwrapped
    task, emb = u.task, u.embodiment
    hit: list[tuple[float, float]] = []
    physics_step = emb.physics_step

    def watched(model, data, nstep):
        physics_step(model, data, nstep)
        if not hit:
            tip, top = task.peg_tip(data), task.hole_top(data)
            off = float(np.max(np.abs(tip[:2] - top[:2])))
            if tip[2] <= top[2] + 0.002 and off <= BLOCK_HALF_WIDTH + 0.005:
                hit.append((float(data.time), off))

    emb.physics_step = watched
    try:
        r = run_episode(env, agent, seed)
    finally:
        emb.physics_step = physics_step
    t, off = hit[0] if hit else (None, None)
    return r.success, t, off


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--agents", default="dp,replay")
    p.add_argument("--embodiment", default="UAM")
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--episodes", type=int, default=8)
    a = p.parse_args()
    torch.set_num_threads(1)
    env = umiable_bench.make("PegInHole", a.embodiment)
    print(f"PegInHole on {a.embodiment}, seeds {a.seed}-{a.seed + a.episodes - 1}: offset of the peg tip from the "
          "hole's centre when it first reaches the block's top (the hole leaves 5 mm)")
    for name in a.agents.split(","):
        agent = make_agent(name)
        rows = [first_contact(env, agent, s) for s in range(a.seed, a.seed + a.episodes)]
        offs = {ok: [1000 * o for s, _, o in rows if o is not None and s == ok] for ok in (True, False)}
        fmt = lambda v: f"{np.median(v):.1f} mm (range {min(v):.1f}-{max(v):.1f})" if v else "-"  # noqa: E731
        every = [1000 * o for _, _, o in rows if o is not None]
        print(f"  {name}: success {sum(r[0] for r in rows)}/{len(rows)}; median offset {fmt(every)}; "
              f"successes {fmt(offs[True])}, failures {fmt(offs[False])}")


if __name__ == "__main__":
    main()
