"""umiable-bench: how UMI-able is a robot?

``import umiable_bench`` registers ``umiable/<Task>-<Embodiment>-v0`` for every task and
embodiment in the registry. It is cheap (gymnasium and numpy, nothing else heavy): the
built-in tasks and embodiments are registered as entry points, and MuJoCo, dm_control and the
controllers' stacks (torch, Pinocchio, numba, ProxSuite) are imported only when an env is made.
"""
from __future__ import annotations

import os

# Headless offscreen rendering by default (EGL via Mesa works without a display).
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

from umiable_bench import registry  # noqa: E402
from umiable_bench.registry import env_id, env_ids, make  # noqa: E402

__version__ = "0.1.0"

# name: entry point, in the order of the ids and the leaderboard's columns
BUILTIN_EMBODIMENTS: dict[str, str] = {
    "Oracle": "umiable_bench.embodiments.oracle:Oracle",
    "UR10e": "umiable_bench.embodiments.ur10e:UR10e",
    "UAM": "umiable_bench.embodiments.uam:UAM",
    "UAMDisturbed": "umiable_bench.embodiments.uam:UAMDisturbed",
}


def _register_builtin() -> None:
    from umiable_bench.tasks import BUILTIN_TASKS

    for name, (entry_point, time_limit) in BUILTIN_TASKS.items():
        registry.register_task(name, entry_point, time_limit=time_limit)
    for name, entry_point in BUILTIN_EMBODIMENTS.items():
        registry.register_embodiment(name, entry_point)


_register_builtin()

__all__ = ["env_id", "env_ids", "make", "registry", "__version__"]
