"""The four tasks of the paper.

The task modules import MuJoCo and dm_control, so this package imports none of them until a
task class is asked for (``from umiable_bench.tasks import PegInHole`` and ``TASK_CLASSES``
still work, importing then): registering the env ids reads only :data:`BUILTIN_TASKS`.
"""
from __future__ import annotations

import importlib

# name: (entry point, time limit in s). The time limit is the class's own ``time_limit`` (the
# paper's timeouts), repeated here so that the ids carry ``max_episode_steps`` without
# importing the task; tests/test_registry.py holds the two equal.
BUILTIN_TASKS: dict[str, tuple[str, float]] = {
    "OpenAndRetrieve": ("umiable_bench.tasks.open_and_retrieve:OpenAndRetrieve", 60.0),
    "PegInHole": ("umiable_bench.tasks.peg_in_hole:PegInHole", 50.0),
    "RotateValve": ("umiable_bench.tasks.rotate_valve:RotateValve", 70.0),
    "PickAndPlace": ("umiable_bench.tasks.pick_and_place:PickAndPlace", 60.0),
}

__all__ = ["BUILTIN_TASKS", "TASK_CLASSES", "OpenAndRetrieve", "PegInHole", "PickAndPlace", "RotateValve"]


def _load(name: str):
    module, _, attr = BUILTIN_TASKS[name][0].partition(":")
    return getattr(importlib.import_module(module), attr)


def __getattr__(name: str):
    if name == "TASK_CLASSES":
        return tuple(_load(n) for n in BUILTIN_TASKS)
    if name in BUILTIN_TASKS:
        return _load(name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
