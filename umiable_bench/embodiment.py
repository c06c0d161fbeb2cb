"""The embodiment interface: a robot that carries the shared gripper and tracks EE references.

An embodiment builds its MJCF into the arena, places itself so the tcp is at a requested
pose on reset, runs its controller at 50 Hz on a :class:`~umiable_bench.reference.Reference`,
and exposes ``tracking_cost`` (``L_track`` of the paper) from the current state, with its
gradient made one declared way (:attr:`Embodiment.gradient_by`,
:mod:`umiable_bench.cost_gradient`). Nothing task-specific lives here; per-task base
placements are the embodiment's own config, keyed by task name.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, ClassVar

import mujoco
import numpy as np
import torch

from umiable_bench.cost_gradient import GRADIENT_BY, adjoint_to_torch, autograd_to_numpy
from umiable_bench.reference import Reference
from umiable_bench.scene import Arena

GRADIENT_MODES = ("exact", "frozen")

class Embodiment(ABC):
    """Base class; subclasses implement ``build``, ``reset``, ``control`` and the tracking cost
    in the form their :attr:`gradient_by` declares."""

    name: ClassVar[str]
    # how the tracking cost's gradient is made, declared (umiable_bench.cost_gradient):
    # "autograd", the class writes tracking_cost in torch; "adjoint", it writes
    # tracking_cost_grad in numpy. The other form is the adapter's. A class that writes the
    # form its declaration does not name is refused when it is defined.
    gradient_by: ClassVar[str] = "autograd"

    def __init_subclass__(cls, **kwargs: Any) -> None:
        """Check the declaration against what the class writes, and give the class the other
        form of its own cost: the adapter of the method it writes (never one inherited from a
        parent that computes the parent's cost)."""
        super().__init_subclass__(**kwargs)
        by = cls.gradient_by
        if by not in GRADIENT_BY:
            raise TypeError(f"{cls.__name__}.gradient_by is {by!r}; expected one of {GRADIENT_BY}")
        own = vars(cls)
        for method, wants in (("tracking_cost", "autograd"), ("tracking_cost_grad", "adjoint")):
            if method in own and by != wants:
                where = next(k.__name__ for k in cls.__mro__ if "gradient_by" in vars(k))
                raise TypeError(
                    f"{cls.__name__} writes {method} but its gradient_by is {by!r} (from {where}), which takes "
                    f"the gradient from {'tracking_cost_grad' if by == 'adjoint' else 'tracking_cost'}: declare "
                    f"gradient_by = {wants!r} in {cls.__name__} to be guided by its own {method}")
        if by == "autograd" and "tracking_cost_grad" not in own:
            cls.tracking_cost_grad = Embodiment.tracking_cost_grad  # autograd of this class's tracking_cost
        if by == "adjoint" and "tracking_cost_grad" in own:
            cls.tracking_cost = _torch_cost_of(own["tracking_cost_grad"])

    def __init__(self) -> None:
        from umiable_bench.embodiments.gripper import Gripper

        self.gripper = Gripper()

    @abstractmethod
    def build(self, arena: Arena, task_name: str) -> None:
        """Attach this robot (with ``self.gripper`` at its flange) to ``arena``."""

    def provenance_config(self) -> dict[str, Any]:
        """This embodiment's configuration for the records' hash (:mod:`umiable_bench.provenance`):
        its public class attributes and constructor configuration (dataclasses, dicts) and the
        gripper's. A subclass adds the module constants and the assets it is built from."""
        from umiable_bench.provenance import public_config

        return {**public_config(self), "gripper": self.gripper.provenance_config()}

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

    def tracking_cost(self, model: mujoco.MjModel, data: mujoco.MjData, actions: torch.Tensor,
                      gradient: str = "exact") -> torch.Tensor:
        """``L_track`` of each ``[B, H, 10]`` relative action from the current state: ``[B]``,
        differentiable in ``actions`` (``gradient="frozen"``: the predicted trajectory held
        fixed). An ``"autograd"`` embodiment writes it; an ``"adjoint"`` one is given the torch
        adapter of the :meth:`tracking_cost_grad` it writes when its class is defined
        (``__init_subclass__``), so reaching this means neither was written."""
        raise NotImplementedError(f"{type(self).__name__} writes no tracking cost: write tracking_cost (gradient_by "
                                  "'autograd') or tracking_cost_grad (gradient_by 'adjoint')")

    def tracking_cost_grad(self, model: mujoco.MjModel, data: mujoco.MjData, actions: np.ndarray,
                           gradient: str = "exact") -> tuple[np.ndarray, np.ndarray]:
        """:meth:`tracking_cost` of float64 ``actions (B, H, 10)`` and its gradient with respect
        to them, in numpy: ``(cost (B,), d cost / d actions (B, H, 10))``. An ``"adjoint"``
        embodiment writes it; an ``"autograd"`` one's is torch's reverse pass through its
        :meth:`tracking_cost`."""
        if self.gradient_by != "autograd":
            raise NotImplementedError(f"{type(self).__name__} declares gradient_by 'adjoint': it must write "
                                      "tracking_cost_grad")
        check_gradient_mode(gradient)
        return autograd_to_numpy(lambda a: self.tracking_cost(model, data, a, gradient), actions)


    def tracking_cost_knots(self, model: mujoco.MjModel, data: mujoco.MjData, actions: np.ndarray) -> np.ndarray:
        """:meth:`tracking_cost`'s terms per knot, ``(B, H)`` for float64 ``actions (B, H, 10)``:
        knot ``k`` is waypoint ``k`` (0.1 s apart), each term the cost's weights
        (:attr:`knot_weights`) on the squares of its predicted tcp's error there (position,
        then ``e_R``); they add up to the cost. What ``benchmarks/cost_fidelity.py`` holds
        against the executed tcp. An embodiment without it raises ``NotImplementedError``."""
        raise NotImplementedError(f"{type(self).__name__} does not report its tracking cost per knot "
                                  "(tracking_cost_knots and knot_weights)")

    @property
    def knot_weights(self) -> np.ndarray:
        """The tracking cost's weights ``(6,)`` on a knot's squared position error (x, y, z)
        and squared rotation error ``e_R`` (:meth:`tracking_cost_knots`)."""
        raise NotImplementedError(f"{type(self).__name__} does not report its tracking cost per knot "
                                  "(tracking_cost_knots and knot_weights)")


def _torch_cost_of(cost_grad):
    """The torch ``tracking_cost`` of one class's numpy ``tracking_cost_grad`` (that class's
    own, as ``super().tracking_cost`` in a subclass means)."""

    def tracking_cost(self, model, data, actions, gradient="exact"):
        check_gradient_mode(gradient)
        return adjoint_to_torch(lambda a: cost_grad(self, model, data, a, gradient), actions)

    tracking_cost.__doc__ = Embodiment.tracking_cost.__doc__
    return tracking_cost


def check_gradient_mode(gradient: str) -> str:
    if gradient not in GRADIENT_MODES:
        raise ValueError(f"gradient mode {gradient!r} is not one of {GRADIENT_MODES}")
    return gradient
