"""Pick-and-Place: lift a can and place it in a bowl.

The can and the bowl are each drawn uniformly within +-15 cm (in x and in y) of their nominal
positions, as in the authors' release, which also puts them 40 cm apart; a draw whose can
would land on or against the bowl (centres closer than :data:`MIN_SEPARATION`) is drawn again
from the same generator, so an episode stays a function of its seed.
"""
from __future__ import annotations

import numpy as np
from dm_control import mjcf

from umiable_bench import geometry as geo
from umiable_bench.scene import Arena, body_id, free_joint_addr, geom_id, in_contact
from umiable_bench.task import InitialState, Task
from umiable_bench.tasks.common import R_DOWN, can_model, rot_z

CAN_RADIUS = 0.03
CAN_HALF_HEIGHT = 0.06
BOWL_INNER_RADIUS = 0.09
BOWL_WALL_HEIGHT = 0.05
BOWL_FLOOR = 0.01
SUCCESS_RADIUS = 0.07
REST_SPEED = 0.05  # m/s: "resting"
# can centre to bowl centre, at least: the bowl's outer wall (9.6 + 0.6 cm), the can (3 cm)
# and room for an open finger (8 cm opening, so a finger 4-5 cm off the can's axis) between them
MIN_SEPARATION = 0.2
MAX_DRAWS = 1000  # rejection sampling gives up (an error) after this many draws


def bowl_model() -> mjcf.RootElement:
    """A static bowl: a floor disc and a ring of wall segments (MuJoCo collides convex geoms)."""
    root = mjcf.RootElement(model="bowl")
    body = root.worldbody.add("body", name="body")
    rgba = [0.2, 0.45, 0.8, 1]
    body.add("geom", name="floor", type="cylinder", size=[BOWL_INNER_RADIUS + 0.01, BOWL_FLOOR / 2],
             pos=[0, 0, BOWL_FLOOR / 2], rgba=rgba)
    n = 16
    seg = np.pi * (BOWL_INNER_RADIUS + 0.006) / n * 1.15
    for i in range(n):
        a = 2 * np.pi * i / n
        r = BOWL_INNER_RADIUS + 0.006
        body.add("geom", name=f"wall{i}", type="box", size=[0.006, seg, BOWL_WALL_HEIGHT / 2],
                 pos=[r * np.cos(a), r * np.sin(a), BOWL_WALL_HEIGHT / 2],
                 quat=[np.cos(a / 2), 0, 0, np.sin(a / 2)], rgba=rgba)
    body.add("site", name="center", pos=[0, 0, BOWL_FLOOR], size=[0.004], group=3)
    return root


class PickAndPlace(Task):
    name = "PickAndPlace"
    time_limit = 60.0
    keypoint_names = ("can_center", "can_top", "bowl_center")
    can_nominal = np.array([0.0, -0.2])
    bowl_nominal = np.array([0.0, 0.2])
    randomisation = 0.15  # +- in x and in y, each of the can and the bowl (the release's)

    # the module constants the props and the success test are built from, by name: the
    # records' configuration hash reads them (Task.provenance_config)
    provenance_constants = (
        "CAN_RADIUS", "CAN_HALF_HEIGHT", "BOWL_INNER_RADIUS", "BOWL_WALL_HEIGHT", "BOWL_FLOOR",
        "SUCCESS_RADIUS", "REST_SPEED", "MIN_SEPARATION", "MAX_DRAWS", "R_DOWN")

    def build(self, arena: Arena) -> None:
        self._top = arena.table_top_z
        self._can = can_model(radius=CAN_RADIUS, half_height=CAN_HALF_HEIGHT)
        arena.add_prop(self._can, pos=(*self.can_nominal, self._top + CAN_HALF_HEIGHT), free=True)
        self._bowl = bowl_model()
        arena.add_prop(self._bowl, pos=(*self.bowl_nominal, self._top))

    def bind(self, model, data, gripper_geoms) -> None:
        super().bind(model, data, gripper_geoms)
        self.can_body = body_id(model, self._can.find("body", "body"))
        self.can_geom = geom_id(model, self._can.find("geom", "geom").full_identifier)
        self.can_qadr, self.can_dadr = free_joint_addr(model, self.can_body)
        # the bowl is static: its attachment frame's body is what we move
        self.bowl_frame = model.body_parentid[body_id(model, self._bowl.find("body", "body"))]
        self.bowl_body = body_id(model, self._bowl.find("body", "body"))

    def draw_positions(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """The can's and the bowl's xy: uniform in their boxes, redrawn while they are closer
        than :data:`MIN_SEPARATION`."""
        r = self.randomisation
        for _ in range(MAX_DRAWS):
            can_xy = self.can_nominal + rng.uniform(-r, r, 2)
            bowl_xy = self.bowl_nominal + rng.uniform(-r, r, 2)
            if np.linalg.norm(can_xy - bowl_xy) >= MIN_SEPARATION:
                return can_xy, bowl_xy
        raise RuntimeError(f"no can and bowl {MIN_SEPARATION} m apart in {MAX_DRAWS} draws "
                           f"(nominal {self.can_nominal}, {self.bowl_nominal}, +-{r} m)")

    def reset(self, model, data, rng) -> InitialState:
        can_xy, bowl_xy = self.draw_positions(rng)
        model.body_pos[self.bowl_frame] = [bowl_xy[0], bowl_xy[1], self._top]
        data.qpos[self.can_qadr:self.can_qadr + 3] = [can_xy[0], can_xy[1], self._top + CAN_HALF_HEIGHT]
        yaw = rng.uniform(-np.pi, np.pi)
        data.qpos[self.can_qadr + 3:self.can_qadr + 7] = [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
        p0 = np.array([-0.15, 0.0, self._top + 0.35]) + rng.uniform(-0.03, 0.03, 3)
        R0 = rot_z(rng.uniform(-0.3, 0.3)) @ R_DOWN
        return InitialState(geo.make_pose(p0, R0), 0.08)

    def can_pose(self, data) -> np.ndarray:
        return geo.make_pose(data.xpos[self.can_body].copy(), data.xmat[self.can_body].reshape(3, 3).copy())

    def bowl_center(self, data) -> np.ndarray:
        return data.xpos[self.bowl_body] + np.array([0.0, 0.0, BOWL_FLOOR])

    def keypoints(self, model, data) -> np.ndarray:
        T = self.can_pose(data)
        top = T[:3, 3] + T[:3, 2] * CAN_HALF_HEIGHT
        return np.stack([T[:3, 3], top, self.bowl_center(data)])

    def success(self, model, data) -> bool:
        c = data.xpos[self.can_body]
        b = self.bowl_center(data)
        # each test only where the ones before it hold (checked at every waypoint; the
        # contact scan costs most): over the bowl, then resting on its floor (bottom near
        # the floor, upright or lying, not falling through), still, and let go
        if not np.linalg.norm(c[:2] - b[:2]) <= SUCCESS_RADIUS:
            return False
        if not (c[2] - b[2] < CAN_HALF_HEIGHT + 0.02 and c[2] - b[2] > CAN_RADIUS - 0.01):
            return False
        if not np.linalg.norm(data.qvel[self.can_dadr:self.can_dadr + 3]) < REST_SPEED:
            return False
        return not in_contact(model, data, self.gripper_geoms, [self.can_geom])

    def carried(self) -> tuple[str, int]:
        return "can", self.can_geom

    def state_summary(self, model, data) -> dict[str, float]:
        c = data.xpos[self.can_body]
        return {"can_to_bowl": float(np.linalg.norm(c[:2] - self.bowl_center(data)[:2])),
                "can_height": float(c[2] - self._top)}
