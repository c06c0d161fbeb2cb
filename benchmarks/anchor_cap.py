"""Where the commanded anchor's cap was chosen: DP on validation seeds, on robots that are none
of the test embodiments.

For each anchor setting (the measured anchor, the commanded one at each cap of ``--caps`` mm
with rotation not capped, and at each ``mm:rad`` pair of ``--capped``, position and rotation
capped), DP with the shipped checkpoints on the
Oracle and on ``LaggyOracle`` (a lag and a wandering offset: a robot whose errors the measured
anchor integrates), ``--episodes`` validation seeds from 2000 on, every task of ``--tasks``.
Each setting's episodes go to ``--out/<setting>/`` through the evaluator, so a killed run
resumes. Prints successes per task and in all, with Wilson 95% intervals, and how LaggyOracle
holds still under each setting (:func:`~umiable_bench.leaderboard.tracking_profile.hold_still`,
PegInHole, ``--hold-seeds`` validation seeds): on how many seeds its largest drift under
"hold where you are" exceeds its largest error to a world-fixed target by more than 1 mm (a
cap below the robot's still-target error drags the anchor along with the robot, and the
drift comes back), and its median drift::

    python benchmarks/anchor_cap.py [--tasks all] [--episodes 40] [--caps 10,20,40]
        [--capped 20:0.1,10:0.1,20:0.05,20:0.2,30:0.1,40:0.1] [--hold-seeds 20] [--workers 2]
        [--out runs/anchor-cap]

Never the test seeds (1000 on), never the UAM: the choice is made where it cannot be tuned to
the table it is reported in.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def _settings(caps: list[float], capped: list[tuple[float, float]]):
    from umiable_bench.anchor import Anchor

    out = [("measured", Anchor())]
    out += [(f"commanded-{c:g}mm", Anchor("commanded", c / 1000)) for c in caps]
    out += [(f"commanded-{c:g}mm-rot{r:g}", Anchor("commanded", c / 1000, r)) for c, r in capped]
    return out


def main(argv: list[str] | None = None) -> int:
    import umiable_bench  # noqa: F401
    import umiable_bench.embodiments.validation  # noqa: F401  (registers LaggyOracle)
    from umiable_bench import registry
    from umiable_bench.env import UmiEnv
    from umiable_bench.leaderboard.evaluate import evaluate, plan_jobs
    from umiable_bench.leaderboard.plan import with_anchor
    from umiable_bench.leaderboard.tracking_profile import hold_still
    from umiable_bench.leaderboard.validate import VALIDATION_SEEDS, check_seeds
    from umiable_bench.metrics import wilson_interval

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", default="all")
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--caps", default="10,20,40", help="mm, comma-separated")
    ap.add_argument("--capped", default="20:0.1,10:0.1,20:0.05,20:0.2,30:0.1,40:0.1",
                    help="position (mm) and rotation (rad) caps, mm:rad comma-separated ('' none)")
    ap.add_argument("--hold-seeds", type=int, default=20)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("runs/anchor-cap"))
    a = ap.parse_args(argv)
    tasks = list(registry.TASKS) if a.tasks == "all" else a.tasks.split(",")
    seed = VALIDATION_SEEDS.start
    check_seeds(seed, a.episodes)
    settings = _settings([float(c) for c in a.caps.split(",") if c],
                         [tuple(map(float, x.split(":"))) for x in a.capped.split(",") if x])
    embodiments = ["Oracle", "LaggyOracle"]
    rows = []
    for name, anchor in settings:
        jobs = with_anchor(plan_jobs(["dp"], tasks, embodiments, a.episodes, seed), anchor)
        recs = evaluate(jobs, a.out / name, workers=a.workers)
        holds = [hold_still(UmiEnv("PegInHole", "LaggyOracle", **jobs[0].env_kwargs), s)
                 for s in range(seed, seed + a.hold_seeds)]
        drifting = sum(h["drift_max_mm"] > h["fixed_max_mm"] + 1.0 for h in holds)
        drift = f"{drifting:>2}/{a.hold_seeds} ({np.median([h['drift_max_mm'] for h in holds]):5.1f} mm)"
        for emb in embodiments:
            got = {t: [bool(r["success"]) for r in recs if r["embodiment"] == emb and r["task"] == t
                       and r["success"] is not None] for t in tasks}
            k, n = sum(map(sum, got.values())), sum(map(len, got.values()))
            lo, hi = wilson_interval(k, n)
            rows.append((name, emb, {t: f"{sum(v)}/{len(v)}" for t, v in got.items()}, k, n, lo, hi,
                         drift if emb == "LaggyOracle" else None))
    print(f"DP, validation seeds {seed}-{seed + a.episodes - 1}, successes per task and in all (Wilson 95%); "
          f"LaggyOracle holding still (PegInHole, seeds {seed}-{seed + a.hold_seeds - 1}): seeds whose drift exceeds "
          "the still-target error, and the median drift")
    head = (f"{'setting':<24} {'embodiment':<12} " + " ".join(f"{t:>16}" for t in tasks)
            + "      all      wilson95   drifting (median)")
    print(head)
    for name, emb, per, k, n, lo, hi, drift in rows:
        d = drift if drift is not None else ""
        print(f"{name:<24} {emb:<12} " + " ".join(f"{per[t]:>16}" for t in tasks)
              + f"  {k:>3}/{n:<4} [{100 * lo:3.0f}-{100 * hi:3.0f}%]  {d}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
