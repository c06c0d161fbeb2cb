"""umiable-bench: how UMI-able is a robot?

``import umiable_bench`` registers ``umiable/<Task>-<Embodiment>-v0`` for every task and
embodiment in the registry.
"""
from __future__ import annotations

import os

# Headless offscreen rendering by default (EGL via Mesa works without a display).
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

from umiable_bench import registry  # noqa: E402
from umiable_bench.registry import env_id, env_ids, make  # noqa: E402

__version__ = "0.1.0"


def _register_builtin() -> None:
    from umiable_bench.embodiments.oracle import Oracle
    from umiable_bench.embodiments.uam import UAM, UAMDisturbed
    from umiable_bench.embodiments.ur10e import UR10e
    from umiable_bench.tasks import TASK_CLASSES

    for cls in TASK_CLASSES:
        registry.register_task(cls.name, cls)
    registry.register_embodiment(Oracle.name, Oracle)
    registry.register_embodiment(UR10e.name, UR10e)
    registry.register_embodiment(UAM.name, UAM)
    registry.register_embodiment(UAMDisturbed.name, UAMDisturbed)


_register_builtin()

__all__ = ["env_id", "env_ids", "make", "registry", "__version__"]
