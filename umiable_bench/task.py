"""The task interface: props, randomisation, task keypoints and an exact success test.

A task owns its props and its success predicate and knows nothing about the robot: it sees
the gripper only through the geom ids the env hands it (to tell "resting" from "held").
Randomisation happens at reset by moving bodies of the one compiled model, so an episode
never recompiles MJCF.
"""
from __future__ import annotations

import sys
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar

import mujoco
import numpy as np

from umiable_bench.scene import Arena, ArenaConfig


@dataclass
class InitialState:
    """Where the gripper starts (tcp pose in the world), how wide it is open, and the width
    it is commanded to during the settle phase (a smaller one squeezes a held object)."""

    T_ee: np.ndarray
    width: float
    grip_command: float | None = None

    @property
    def command(self) -> float:
        return self.width if self.grip_command is None else self.grip_command


class Task(ABC):
    """Base class for the four tasks."""

    name: ClassVar[str]
    time_limit: ClassVar[float]
    keypoint_names: ClassVar[tuple[str, ...]]
    arena_config: ClassVar[ArenaConfig] = ArenaConfig()

    # the names of the module constants (of the module that defines the class) that the
    # task's props and success test are built from: provenance_config reads them
    provenance_constants: ClassVar[tuple[str, ...]] = ()

    def provenance_config(self) -> dict[str, Any]:
        """This task's configuration for the records' hash (:mod:`umiable_bench.provenance`):
        its public class attributes (time limit, randomisation ranges, arena), constructor
        configuration, and the module constants it names in ``provenance_constants``."""
        from umiable_bench.provenance import public_config

        module = vars(sys.modules[type(self).__module__])
        return {**public_config(self), "constants": {n: module[n] for n in self.provenance_constants}}

    @property
    def n_keypoints(self) -> int:
        return len(self.keypoint_names)

    @abstractmethod
    def build(self, arena: Arena) -> None:
        """Add this task's props to the arena."""

    def bind(self, model: mujoco.MjModel, data: mujoco.MjData, gripper_geoms: np.ndarray) -> None:
        """Resolve ids after compile; ``gripper_geoms`` are every geom of the gripper."""
        self.gripper_geoms = np.asarray(gripper_geoms)

    @abstractmethod
    def reset(self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> InitialState:
        """Randomise props (after ``mj_resetData``) and return the gripper's start."""

    def after_robot_reset(self, model: mujoco.MjModel, data: mujoco.MjData, T_tcp: np.ndarray) -> None:
        """Hook once the robot is placed (e.g. put the peg between the fingers)."""

    @abstractmethod
    def keypoints(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        """Task keypoints ``(K, 3)`` in the world frame (object and target points)."""

    @abstractmethod
    def success(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        """The exact success predicate on the current state."""

    def state_summary(self, model: mujoco.MjModel, data: mujoco.MjData) -> dict[str, float]:
        """Task quantities for ``info`` and debugging (door opening, valve angle...)."""
        return {}

    def stages(self, model: mujoco.MjModel, data: mujoco.MjData) -> dict[str, bool]:
        """The task's intermediate goals and whether the current state has reached each (e.g.
        OpenAndRetrieve's door open): an episode records when each was first reached
        (:class:`umiable_bench.env_parts.StageWatch`), so a failure shows the phase it ended in."""
        return {}

    def carried(self) -> tuple[str, int] | None:
        """The object the gripper carries in this task, its name and geom id, or None: its
        leaving the closed fingers is a drop, which an episode's failure names first
        (:class:`umiable_bench.env_parts.DropWatch`)."""
        return None
