"""The embodiment interface: a robot that carries the shared gripper and tracks EE references.

An embodiment builds its MJCF into the arena, places itself so the tcp is at a requested
pose on reset, runs its controller at 50 Hz on a :class:`~umiable_bench.reference.Reference`,
and exposes ``tracking_cost`` (``L_track`` of the paper) from the current state. Nothing
task-specific lives here; per-task base placements are the embodiment's own config, keyed by
task name.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, ClassVar

import mujoco
import numpy as np
import torch

from umiable_bench.reference import Reference
from umiable_bench.scene import Arena

GRADIENT_MODES = ("exact", "frozen")

class Embodiment(ABC):
    """Base class; subclasses implement ``build``, ``reset``, ``control``, ``tracking_cost``."""

    name: ClassVar[str]

    def __init__(self) -> None:
        from umiable_bench.embodiments.gripper import Gripper

        self.gripper = Gripper()

    @abstractmethod
    def build(self, arena: Arena, task_name: str) -> None:
        """Attach this robot (with ``self.gripper`` at its flange) to ``arena``."""

    def bind(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Resolve ids in the compiled model."""
        self.gripper.bind(model)

    @abstractmethod
    def reset(self, model: mujoco.MjModel, data: mujoco.MjData, T_ee: np.ndarray,
              rng: np.random.Generator) -> None:
        """Put the robot at rest with its tcp at ``T_ee`` (world frame)."""

    @abstractmethod
    def control(self, model: mujoco.MjModel, data: mujoco.MjData, ref: Reference,
                t: float) -> dict[str, Any]:
        """One 50 Hz control tick at time ``t`` into ``ref``: write ``data.ctrl``/mocap.

        Returns the controller status for ``info["controller"]`` (never raises on a solver
        failure: it holds or falls back and says so).
        """

    def physics_step(self, model: mujoco.MjModel, data: mujoco.MjData, nstep: int) -> None:
        """Advance physics by ``nstep`` steps (embodiments with disturbances override)."""
        mujoco.mj_step(model, data, nstep)

    def failure(self, model: mujoco.MjModel, data: mujoco.MjData) -> str | None:
        """A reason to end the episode as a failure (e.g. a UAM far outside the arena)."""
        return None

    def ee_pose(self, data: mujoco.MjData) -> np.ndarray:
        return self.gripper.tcp_pose(data)

    @abstractmethod
    def tracking_cost(self, model: mujoco.MjModel, data: mujoco.MjData, actions: torch.Tensor,
                      gradient: str = "exact") -> torch.Tensor:
        """``L_track`` of each ``[B, H, 10]`` relative action from the current state: ``[B]``."""


def _owner(cls: type, name: str) -> type | None:
    """The class in ``cls``'s method resolution order that defines ``name`` itself."""
    return next((k for k in cls.__mro__ if name in vars(k)), None)


def numpy_tracking_cost_grad(embodiment: Embodiment):
    """The embodiment's numpy cost-and-gradient (``tracking_cost_grad(model, data, actions,
    gradient) -> (cost (B,), d cost / d actions (B, 16, 10))``), where it is the gradient of
    *this* embodiment's ``tracking_cost``; None otherwise, and guidance then differentiates
    ``tracking_cost`` with autograd.

    The numpy path counts only where the class that defines it is the class that defines
    ``tracking_cost``, or a subclass of that one. A robot that subclasses the Oracle, the UR10e
    or the UAM and writes its own ``tracking_cost`` inherits its parent's numpy path, which
    computes the parent's cost (the Oracle's is zero): taking it would silently guide the new
    robot by another robot's cost. The same holds for an instance attribute: a
    ``tracking_cost`` set on the instance is its own, and an inherited numpy path is not."""
    own = vars(embodiment)
    if "tracking_cost_grad" in own:
        fn = own["tracking_cost_grad"]
    elif "tracking_cost" in own:
        return None
    else:
        grad_owner = _owner(type(embodiment), "tracking_cost_grad")
        if grad_owner is None or not issubclass(grad_owner, _owner(type(embodiment), "tracking_cost")):
            return None
        fn = getattr(embodiment, "tracking_cost_grad")  # (the UR10e's is a property: None in its reference code)
    return fn if callable(fn) else None


def check_gradient_mode(gradient: str) -> str:
    if gradient not in GRADIENT_MODES:
        raise ValueError(f"gradient mode {gradient!r} is not one of {GRADIENT_MODES}")
    return gradient
