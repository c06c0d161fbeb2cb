"""Rotate-Valve: turn a valve handle by at least pi (counter-clockwise seen from above) from
its start, to the target. The valve's position, height and start angle are randomised.

The valve is a lever (a bar through a hub) on a vertical hinge with friction and damping,
so it stays where it is left; it sits on a pipe stand whose top is 8-22 cm above the table.
"""
from __future__ import annotations

import numpy as np
from dm_control import mjcf

from umiable_bench.scene import Arena, body_id, joint_id
from umiable_bench.task import InitialState, Task
from umiable_bench.tasks.common import R_DOWN, rot_z
from umiable_bench import geometry as geo

BAR_HALF_LENGTH = 0.1
BAR_RADIUS = 0.008
HUB_RADIUS = 0.025
TARGET_TURN = np.pi
HEIGHT_RANGE = (0.08, 0.22)


def valve_model() -> mjcf.RootElement:
    root = mjcf.RootElement(model="valve")
    stand = root.worldbody.add("body", name="stand")
    # the pipe reaches below the table top, so the stand's height is just the frame's z
    stand.add("geom", name="pipe", type="cylinder", size=[0.02, 0.15], pos=[0, 0, -0.16],
              rgba=[0.5, 0.5, 0.55, 1])
    handle = stand.add("body", name="handle")
    handle.add("joint", name="hinge", type="hinge", axis=[0, 0, 1], damping=0.3,
               frictionloss=0.15, armature=0.005)
    handle.add("geom", name="hub", type="cylinder", size=[HUB_RADIUS, 0.01], mass=0.2, rgba=[0.8, 0.1, 0.1, 1])
    handle.add("geom", name="bar", type="capsule", fromto=[-BAR_HALF_LENGTH, 0, 0, BAR_HALF_LENGTH, 0, 0],
               size=[BAR_RADIUS], mass=0.1, rgba=[0.8, 0.1, 0.1, 1], friction=[0.8, 0.01, 0.0001])
    return root


class RotateValve(Task):
    name = "RotateValve"
    time_limit = 70.0
    keypoint_names = ("hub", "bar_end", "bar_end_target")
    valve_nominal = np.array([0.05, 0.0])
    valve_range = np.array([0.1, 0.15])

    # the module constants the props and the success test are built from, by name: the
    # records' configuration hash reads them (Task.provenance_config)
    provenance_constants = (
        "BAR_HALF_LENGTH", "BAR_RADIUS", "HUB_RADIUS", "TARGET_TURN", "HEIGHT_RANGE", "R_DOWN")

    def build(self, arena: Arena) -> None:
        self._top = arena.table_top_z
        self._valve = valve_model()
        arena.add_prop(self._valve, pos=(0.05, 0, self._top + 0.15))

    def bind(self, model, data, gripper_geoms) -> None:
        super().bind(model, data, gripper_geoms)
        self.stand_body = body_id(model, self._valve.find("body", "stand"))
        self.stand_frame = model.body_parentid[self.stand_body]
        self.handle_body = body_id(model, self._valve.find("body", "handle"))
        j = joint_id(model, self._valve.find("joint", "hinge").full_identifier)
        self.hinge_qadr = int(model.jnt_qposadr[j])
        self.start_angle = 0.0

    def reset(self, model, data, rng) -> InitialState:
        xy = self.valve_nominal + rng.uniform(-1, 1, 2) * self.valve_range
        h = rng.uniform(*HEIGHT_RANGE)
        model.body_pos[self.stand_frame] = [xy[0], xy[1], self._top + h]
        self.start_angle = float(rng.uniform(-np.pi, np.pi))
        data.qpos[self.hinge_qadr] = self.start_angle
        p0 = np.array([-0.12, 0.0, self._top + h + 0.2]) + rng.uniform(-0.04, 0.04, 3)
        R0 = rot_z(rng.uniform(-0.3, 0.3)) @ R_DOWN
        return InitialState(geo.make_pose(p0, R0), 0.08)

    def angle(self, data) -> float:
        return float(data.qpos[self.hinge_qadr])

    def turned(self, data) -> float:
        return self.angle(data) - self.start_angle

    def hub(self, data) -> np.ndarray:
        return data.xpos[self.handle_body].copy()

    def keypoints(self, model, data) -> np.ndarray:
        c = self.hub(data)
        a, t = self.angle(data), self.start_angle + TARGET_TURN
        r = BAR_HALF_LENGTH
        return np.stack([c, c + r * np.array([np.cos(a), np.sin(a), 0.0]),
                         c + r * np.array([np.cos(t), np.sin(t), 0.0])])

    def success(self, model, data) -> bool:
        return self.turned(data) >= TARGET_TURN

    def state_summary(self, model, data) -> dict[str, float]:
        return {"valve_turned": self.turned(data)}
