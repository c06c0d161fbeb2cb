"""``Hand``: the gripper held by a person's hand, for recording demonstrations, never for scoring.

UMI's demonstrations are made by a person holding the gripper. A hand follows the intended
path in free space to a few millimetres, but pushes on what it touches with tens of newtons
and twists with a few newton metres; it does not push through a door panel with a kilonewton
as the Oracle's weld does (``benchmarks/demo_forces.py``). Here the Oracle's flying gripper is
held to the same mocap target not by a weld but by a force-limited spring: six actuators on
the mount, each a stiff, critically damped spring along one axis of the target frame (MuJoCo's
site transmission with a ``refsite``, so the spring acts on the mount's offset and rotation
vector in the target frame), their forces clipped to :data:`FORCE_LIMIT` per axis and their
torques to :data:`TORQUE_LIMIT`; gravity is compensated on the gripper's bodies (``gravcomp``),
as a hand holds its gripper's weight without thinking, but not on what it grasps.

When the hand meets resistance its tcp stops short of the plan, and the demonstration shows it:
the observation has the stalled tcp while the label (the plan seen from the measured tcp,
:func:`~umiable_bench.collect.relative_action`) keeps pushing. On the Oracle that state never
occurs, so a policy trained on it never learns to push on.

It is **not** one of the suite's 16 envs and it is not scored: importing this module registers
it (so every task pairs with it), and ``umiable --plugin umiable_bench.embodiments.hand collect
--embodiment Hand ...`` records on it. The evaluated Oracle keeps the paper's perfect tracking:
it is the reference every UMI-ability is a fraction of, and the paper's flying gripper.
Its tracking cost is the Oracle's (zero).
"""
from __future__ import annotations

import mujoco
import numpy as np

from umiable_bench import registry
from umiable_bench.embodiments.oracle import Oracle
from umiable_bench.scene import Arena

NAME = "Hand"
FORCE_LIMIT = 30.0  # N per axis of the target frame (at most 52 N in all): a firm push of a hand
TORQUE_LIMIT = 2.0  # N m per axis: a wrist's twist on a held gripper
STIFFNESS = 1500.0  # N/m: 2 mm of lag per 3 N of effort, a hand's accuracy in free space
ROT_STIFFNESS = 20.0  # N m/rad
GRIPPER_MASS = 0.53  # kg (assets/umi_gripper.xml: the body and both fingers)
GRIPPER_INERTIA = 0.0008  # kg m^2 (its largest principal inertia)


def _spring(stiffness: float, inertia: float, limit: float) -> dict:
    """A critically damped spring on one axis (force = -k x - c v, clipped to +-limit)."""
    damping = 2.0 * np.sqrt(stiffness * inertia)
    return {"gaintype": "fixed", "biastype": "affine", "gainprm": [stiffness],
            "biasprm": [0.0, -stiffness, -damping], "forcelimited": "true", "forcerange": [-limit, limit],
            "ctrllimited": "false"}


def contact_force(model: mujoco.MjModel, data: mujoco.MjData, gripper: set[int],
                  parts: set[int] | None = None) -> float:
    """The summed normal force (N) of the contacts between a geom of ``parts`` (default all of
    ``gripper``, the gripper's geoms) and a geom that is not the gripper's: what the gripper
    presses on the world with, the fingers' squeeze included unless ``parts`` leaves them out."""
    parts = gripper if parts is None else parts
    total, f = 0.0, np.zeros(6)
    for i in range(data.ncon):
        g1, g2 = data.contact[i].geom1, data.contact[i].geom2
        if (g1 in parts and g2 not in gripper) or (g2 in parts and g1 not in gripper):
            mujoco.mj_contactForce(model, data, i, f)
            total += abs(f[0])
    return total


class Hand(Oracle):
    name = NAME

    def hold(self, arena: Arena, frame) -> None:
        """Six force-limited springs from the mocap target to the mount, instead of the weld."""
        grip = self.gripper.mount.add("site", name="hand_grip", pos=[0, 0, 0], size=[0.005])
        target = self._mocap.add("site", name="hand_target", pos=[0, 0, 0], size=[0.005])
        for body in self.gripper.mjcf_model.find_all("body"):
            body.gravcomp = 1.0
        for i, axis in enumerate("xyz"):
            for kind, k, inertia, limit, col in (("force", STIFFNESS, GRIPPER_MASS, FORCE_LIMIT, i),
                                                 ("torque", ROT_STIFFNESS, GRIPPER_INERTIA, TORQUE_LIMIT, 3 + i)):
                gear = [0.0] * 6
                gear[col] = 1.0
                arena.root.actuator.add("general", name=f"hand_{kind}_{axis}", site=grip, refsite=target,
                                        gear=gear, **_spring(k, inertia, limit))


registry.register_embodiment(NAME, Hand)
