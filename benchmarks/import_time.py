"""What ``import umiable_bench`` and ``umiable --help`` cost, beside ``import gymnasium, numpy``.

Each figure is one fresh interpreter (``python -c ...``, or the ``umiable`` console script),
timed from start to exit, ``--repeats`` times in turns; the median is printed with its peak
resident memory (the child's own ``ru_maxrss``, from ``wait4``). The baseline is the floor:
``umiable_bench`` registers its ids with gymnasium, so it cannot be cheaper than importing
gymnasium and numpy. Goal: ``import umiable_bench`` and ``umiable --help`` under 0.5 s, and
no embodiment stack (torch, Pinocchio, numba, ProxSuite, MuJoCo) imported by either.

    python benchmarks/import_time.py [--repeats 7]
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

GOAL_S = 0.5
HEAVY = ("torch", "pinocchio", "numba", "proxsuite", "mujoco", "dm_control")


def _console_script() -> list[str]:
    script = Path(sys.executable).with_name("umiable")
    if script.exists():
        return [str(script), "--help"]
    return [sys.executable, "-m", "umiable_bench.cli", "--help"]


CASES = {
    "import gymnasium, numpy": [sys.executable, "-c", "import gymnasium, numpy"],
    "import umiable_bench": [sys.executable, "-c", "import umiable_bench"],
    "umiable --help": _console_script(),
}


def run_once(cmd: list[str]) -> tuple[float, float]:
    """Wall seconds and peak RSS (MB) of one fresh process."""
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    p.returncode = os.waitstatus_to_exitcode(status)
    err = p.stderr.read().decode() if p.stderr else ""
    p.stderr.close()
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {p.returncode}:\n{err}")
    return wall, usage.ru_maxrss / 1024.0  # Linux: kilobytes


def heavy_modules() -> list[str]:
    code = ("import sys, umiable_bench; "
            f"print(','.join(m for m in {HEAVY!r} if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    return [m for m in out.stdout.strip().split(",") if m]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=7)
    args = p.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    runs: dict[str, list[tuple[float, float]]] = {k: [] for k in CASES}
    run_once(CASES["import umiable_bench"])  # warm the file cache (and any bytecode) first
    for _ in range(args.repeats):
        for name, cmd in CASES.items():  # in turns, so a busy moment hits every case alike
            runs[name].append(run_once(cmd))
    base = statistics.median(w for w, _ in runs["import gymnasium, numpy"])
    print(f"{'command':<26} {'median s':>9} {'min s':>7} {'peak RSS MB':>12} {'x baseline':>11}")
    for name, rs in runs.items():
        med = statistics.median(w for w, _ in rs)
        rss = max(r for _, r in rs)
        print(f"{name:<26} {med:9.3f} {min(w for w, _ in rs):7.3f} {rss:12.0f} {med / base:11.2f}")
    print(f"({args.repeats} fresh processes each, {sys.executable})")
    heavy = heavy_modules()
    print("heavy modules loaded by `import umiable_bench`: " + (", ".join(heavy) if heavy else "none"))
    worst = max(statistics.median(w for w, _ in runs[k]) for k in ("import umiable_bench", "umiable --help"))
    print(f"goal: both under {GOAL_S} s -> {'met' if worst < GOAL_S else 'NOT met'} (worst median {worst:.3f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
