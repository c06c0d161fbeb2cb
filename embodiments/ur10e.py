"""UR10e: a fixed-base 6-DoF arm with velocity-limited differential IK (paper Eq. 5-6).

The MJCF (``assets/ur10e.xml``) is written from the published DH parameters; the shared
gripper is attached at the flange, and Pinocchio loads that same robot MJCF for the
controller's kinematics. The arm stands on a pedestal at table height on the -x side of the
table, facing +x; where exactly is per task (:data:`BASE_PLACEMENT`), chosen so the task is
reachable but the demonstrations take the arm near the edge of its workspace (the paper:
"UR10e slows down near its kinematic limits").
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import torch
from dm_control import mjcf

from umiable_bench import geometry as geo
from umiable_bench.embodiment import Embodiment, check_gradient_mode
from umiable_bench.embodiments.gripper import TCP_OFFSET
from umiable_bench.embodiments.ik import IKConfig, VelocityLimitedIK, ik_tracking_cost
from umiable_bench.embodiments.kinematics import PinocchioArm, model_from_mjcf_string
from umiable_bench.reference import CONTROL_DT, POLICY_DT, Reference
from umiable_bench.scene import Arena, actuator_id, joint_id

ASSET = Path(__file__).parent / "assets" / "ur10e.xml"
JOINTS = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
# datasheet joint speed limits: base and shoulder 120 deg/s, elbow and wrists 180 deg/s
QD_MAX = np.deg2rad([120.0, 120.0, 180.0, 180.0, 180.0, 180.0])
# elbow up, wrist down (tool z along -z of the world with the base turned to face +x); the
# reset IK starts from the task's home posture and the IK regularises toward it.
Q_HOME = np.array([0.0, -1.57, 1.57, 1.57, 1.57, 1.57])
# RotateValve: the wrist flipped (wrist_1 and wrist_2 at -pi/2). Q_HOME's tool frame is the
# tasks' "down" orientation turned by pi about the tool axis, so from it the reset IK starts
# wrist_3 near -pi/2 or 3 pi/2, about 2 rad from a +-2 pi limit; the valve's caging turn
# needs up to 3.5 rad of wrist_3 one way, and 4 of 20 replays ran into the limit. Flipped,
# the same tool orientation has wrist_3 near +pi/2, centred. Not for the other tasks: with a
# horizontal tool the flipped wrist hangs its housings 10-16 cm below the tool, into the table.
HOME_POSTURE: dict[str, np.ndarray] = {
    "RotateValve": np.array([0.0, -1.5708, 1.5708, -1.5708, -1.5708, 1.5708]),
}
BASE_YAW = np.pi  # the UR zero pose stretches along base -x; turned, it reaches toward +x
# (x, y, height above the table top) of the base, per task; a pedestal carries it.
BASE_PLACEMENT: dict[str, tuple[float, float, float]] = {
    "OpenAndRetrieve": (-0.95, -0.05, 0.3),
    "PegInHole": (-0.75, 0.0, 0.3),
    "RotateValve": (-0.75, 0.0, 0.3),
    "PickAndPlace": (-0.9, 0.0, 0.3),
}
DEFAULT_BASE = (-0.8, 0.0, 0.3)


class UR10e(Embodiment):
    name = "UR10e"

    def __init__(self, ik_config: IKConfig | None = None, base_placement: dict | None = None) -> None:
        super().__init__()
        self.ik_config = ik_config or IKConfig()
        self.base_placement = dict(BASE_PLACEMENT if base_placement is None else base_placement)

    def build(self, arena: Arena, task_name: str) -> None:
        robot = mjcf.from_path(str(ASSET))
        robot.find("site", "flange").attach(self.gripper.mjcf_model)
        # the gripper's own bodies are not gravity compensated by the asset: the arm's
        # controller does it, as for the links
        for body in self.gripper.mjcf_model.find_all("body"):
            body.gravcomp = 1
        # Pinocchio reads the very robot MJCF MuJoCo will simulate (before it is attached,
        # in its own base frame: the arm's kinematics are computed in that frame).
        self.arm = PinocchioArm(model_from_mjcf_string(robot.to_xml_string()), "umi_gripper/mount", TCP_OFFSET)
        if self.arm.joint_names != list(JOINTS):
            raise RuntimeError(f"unexpected UR10e chain {self.arm.joint_names}")
        self.q_home = HOME_POSTURE.get(task_name, Q_HOME)
        self.ik = VelocityLimitedIK(self.arm, QD_MAX, self.ik_config, q_posture=self.q_home)
        x, y, h = self.base_placement.get(task_name, DEFAULT_BASE)
        z = arena.table_top_z + h
        self.T_world_base = geo.make_pose(np.array([x, y, z]), _rot_z(BASE_YAW))
        self.T_base_world = geo.pose_inv(self.T_world_base)
        arena.root.worldbody.add("geom", name="ur10e_pedestal", type="box", size=[0.1, 0.1, z / 2],
                                 pos=[x, y, z / 2], rgba=[0.3, 0.3, 0.32, 1])
        frame = arena.attach_robot(robot, pos=(x, y, z), quat=geo.mat_to_quat(_rot_z(BASE_YAW)))
        self.robot = robot
        self._frame = frame

    def bind(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        super().bind(model, data)
        r = self.robot
        jids = [joint_id(model, r.find("joint", n).full_identifier) for n in JOINTS]
        self.qadr = np.array([model.jnt_qposadr[j] for j in jids])
        self.dadr = np.array([model.jnt_dofadr[j] for j in jids])
        self.act_p = np.array([actuator_id(model, r.find("actuator", f"{n}_p").full_identifier) for n in JOINTS])
        self.act_v = np.array([actuator_id(model, r.find("actuator", f"{n}_v").full_identifier) for n in JOINTS])

    # ------------------------------------------------------------------ state
    def joint_positions(self, data: mujoco.MjData) -> np.ndarray:
        return data.qpos[self.qadr].copy()

    def reset(self, model, data, T_ee, rng) -> None:
        self.ik.reset()
        T_b = self.T_base_world @ T_ee
        q, err = self.ik.solve_pose(self.q_home, T_b[:3, 3], T_b[:3, :3])
        if err > 1e-6:
            raise ValueError(f"UR10e cannot reach the start pose {np.round(T_ee[:3, 3], 3).tolist()} "
                             f"(IK error {err:.3g}); move its base ({self.T_world_base[:3, 3].round(3).tolist()})")
        data.qpos[self.qadr] = q
        data.qvel[self.dadr] = 0.0
        data.ctrl[self.act_p] = q
        data.ctrl[self.act_v] = 0.0

    def control(self, model, data, ref: Reference, t: float) -> dict[str, Any]:
        q = data.qpos[self.qadr]
        p, R = ref.pose_at(t + CONTROL_DT)
        Tb = self.T_base_world
        dq, status = self.ik.control_step(q, Tb[:3, :3] @ p + Tb[:3, 3], Tb[:3, :3] @ R, CONTROL_DT)
        data.ctrl[self.act_p] = q + dq
        data.ctrl[self.act_v] = dq / CONTROL_DT
        return status

    # ------------------------------------------------------------------ L_track
    def tracking_cost(self, model, data, actions: torch.Tensor, gradient: str = "exact",
                      solver: str = "active_set") -> torch.Tensor:
        check_gradient_mode(gradient)
        q0 = data.qpos[self.qadr].copy()
        x, R = self.arm.fk(q0)
        return ik_tracking_cost(self.ik, q0, geo.make_pose(x, R), actions, POLICY_DT, gradient, solver)


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
