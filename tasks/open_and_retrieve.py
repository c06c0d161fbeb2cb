"""Open-And-Retrieve: slide a cabinet door open, pick the can inside, place it on the cabinet
top. The can's position inside the cabinet is randomised (+-5 cm).

The cabinet opens toward the robot (-x). Its door slides along +y on a frictional slide joint;
a handle near its -y edge is what the hand pushes.
"""
from __future__ import annotations

import numpy as np
from dm_control import mjcf

from umiable_bench import geometry as geo
from umiable_bench.scene import Arena, body_id, free_joint_addr, geom_id, in_contact, joint_id
from umiable_bench.task import InitialState, Task
from umiable_bench.tasks.common import R_DOWN, can_model, rot_z
from umiable_bench.tasks.pick_and_place import CAN_HALF_HEIGHT, CAN_RADIUS, REST_SPEED

CAB_CENTER = np.array([0.15, -0.05])
CAB_HALF_DEPTH = 0.14  # x
CAB_HALF_WIDTH = 0.25  # y
CAB_HEIGHT = 0.28
WALL = 0.01
DOOR_THICK = 0.012
DOOR_RANGE = 0.34
DOOR_OPEN = 0.2  # slid at least this far counts as open
HANDLE_Y = -CAB_HALF_WIDTH + 0.05  # door frame
HANDLE_HALF = np.array([0.012, 0.008, 0.04])
CAN_NOMINAL = np.array([0.0, -0.10])  # cabinet frame, on its floor


def cabinet_model() -> mjcf.RootElement:
    root = mjcf.RootElement(model="cabinet")
    body = root.worldbody.add("body", name="body")
    hx, hy, H, t = CAB_HALF_DEPTH, CAB_HALF_WIDTH, CAB_HEIGHT, WALL
    rgba = [0.75, 0.72, 0.65, 1]
    for name, pos, size in [
        ("floor", [0, 0, t / 2], [hx, hy, t / 2]),
        ("top", [0, 0, H - t / 2], [hx, hy, t / 2]),
        ("back", [hx - t / 2, 0, H / 2], [t / 2, hy, H / 2]),
        ("side_l", [0, -hy + t / 2, H / 2], [hx, t / 2, H / 2]),
        ("side_r", [0, hy - t / 2, H / 2], [hx, t / 2, H / 2]),
    ]:
        body.add("geom", name=name, type="box", pos=pos, size=size, rgba=rgba, friction=[0.7, 0.01, 0.0001])
    body.add("site", name="top_center", pos=[0, 0, H], size=[0.004], group=3)
    door = body.add("body", name="door", pos=[-hx - DOOR_THICK / 2 - 0.001, 0, H / 2])
    door.add("joint", name="slide", type="slide", axis=[0, 1, 0], range=[0, DOOR_RANGE],
             damping=2.0, frictionloss=1.0, armature=0.1)
    door.add("geom", name="panel", type="box", size=[DOOR_THICK / 2, hy, H / 2 - 0.002], mass=0.6,
             rgba=[0.55, 0.65, 0.75, 0.9])
    hh = HANDLE_HALF
    door.add("geom", name="handle", type="box", pos=[-DOOR_THICK / 2 - hh[0], HANDLE_Y, 0], size=hh.tolist(),
             mass=0.05, rgba=[0.2, 0.2, 0.2, 1], friction=[0.9, 0.01, 0.0001])
    return root


class OpenAndRetrieve(Task):
    name = "OpenAndRetrieve"
    time_limit = 60.0
    keypoint_names = ("handle", "can_center", "can_top", "cabinet_top")
    randomisation = 0.05

    # the module constants the props and the success test are built from, by name: the
    # records' configuration hash reads them (Task.provenance_config)
    provenance_constants = (
        "CAB_CENTER", "CAB_HALF_DEPTH", "CAB_HALF_WIDTH", "CAB_HEIGHT", "WALL", "DOOR_THICK", "DOOR_RANGE",
        "DOOR_OPEN", "HANDLE_Y", "HANDLE_HALF", "CAN_NOMINAL", "CAN_RADIUS", "CAN_HALF_HEIGHT", "REST_SPEED",
        "R_DOWN")

    def build(self, arena: Arena) -> None:
        self._top = arena.table_top_z
        self._cab = cabinet_model()
        arena.add_prop(self._cab, pos=(CAB_CENTER[0], CAB_CENTER[1], self._top))
        self._can = can_model(radius=CAN_RADIUS, half_height=CAN_HALF_HEIGHT)
        arena.add_prop(self._can, pos=(CAB_CENTER[0], CAB_CENTER[1] - 0.1, self._top + WALL + CAN_HALF_HEIGHT),
                       free=True)

    def bind(self, model, data, gripper_geoms) -> None:
        super().bind(model, data, gripper_geoms)
        self.cab_body = body_id(model, self._cab.find("body", "body"))
        self.door_body = body_id(model, self._cab.find("body", "door"))
        self.handle_geom = geom_id(model, self._cab.find("geom", "handle").full_identifier)
        self.door_qadr = int(model.jnt_qposadr[joint_id(model, self._cab.find("joint", "slide").full_identifier)])
        self.can_body = body_id(model, self._can.find("body", "body"))
        self.can_geom = geom_id(model, self._can.find("geom", "geom").full_identifier)
        self.can_qadr, self.can_dadr = free_joint_addr(model, self.can_body)

    def reset(self, model, data, rng) -> InitialState:
        r = self.randomisation
        xy = CAB_CENTER + CAN_NOMINAL + rng.uniform(-r, r, 2)
        data.qpos[self.can_qadr:self.can_qadr + 3] = [xy[0], xy[1], self._top + WALL + CAN_HALF_HEIGHT]
        yaw = rng.uniform(-np.pi, np.pi)
        data.qpos[self.can_qadr + 3:self.can_qadr + 7] = [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
        data.qpos[self.door_qadr] = 0.0
        p0 = np.array([-0.2, -0.1, self._top + 0.35]) + rng.uniform(-0.04, 0.04, 3)
        R0 = rot_z(rng.uniform(-0.3, 0.3)) @ R_DOWN
        return InitialState(geo.make_pose(p0, R0), 0.08)

    # -- quantities the demonstrator and the success test share ---------------------------
    @property
    def front_x(self) -> float:
        """x of the door's outer face."""
        return CAB_CENTER[0] - CAB_HALF_DEPTH - DOOR_THICK - 0.001

    def door_opening(self, data) -> float:
        return float(data.qpos[self.door_qadr])

    def handle_pos(self, data) -> np.ndarray:
        return data.geom_xpos[self.handle_geom].copy()

    def can_pos(self, data) -> np.ndarray:
        return data.xpos[self.can_body].copy()

    def cabinet_top(self, data) -> np.ndarray:
        return data.xpos[self.cab_body] + np.array([0, 0, CAB_HEIGHT])

    def keypoints(self, model, data) -> np.ndarray:
        c = data.xpos[self.can_body]
        R = data.xmat[self.can_body].reshape(3, 3)
        return np.stack([self.handle_pos(data), c, c + R[:, 2] * CAN_HALF_HEIGHT, self.cabinet_top(data)])

    def success(self, model, data) -> bool:
        if self.door_opening(data) < DOOR_OPEN:
            return False
        c = data.xpos[self.can_body]
        top = self.cabinet_top(data)
        on_top = (abs(c[0] - top[0]) <= CAB_HALF_DEPTH - 0.01 and abs(c[1] - top[1]) <= CAB_HALF_WIDTH - 0.01
                  and CAN_RADIUS - 0.01 <= c[2] - top[2] <= CAN_HALF_HEIGHT + 0.01)
        still = np.linalg.norm(data.qvel[self.can_dadr:self.can_dadr + 3]) < REST_SPEED
        released = not in_contact(model, data, self.gripper_geoms, [self.can_geom])
        return bool(on_top and still and released)

    def stages(self, model, data) -> dict[str, bool]:
        return {"door_open": self.door_opening(data) >= DOOR_OPEN}

    def carried(self) -> tuple[str, int]:
        return "can", self.can_geom

    def state_summary(self, model, data) -> dict[str, float]:
        c = data.xpos[self.can_body]
        return {"door_opening": self.door_opening(data),
                "can_above_top": float(c[2] - self.cabinet_top(data)[2])}
