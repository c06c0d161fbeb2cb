"""Peg-In-Hole: insert a 1 cm square peg, which starts in the gripper, into a 2 cm square hole.

The hole block sits on the table at a randomised position, within +-12 cm in x and +-30 cm in
y of its nominal one (the authors' release moves its wall over y +-30 cm at a fixed x); 50 s
time limit (the paper's "50 s timeout if not pegged").
"""
from __future__ import annotations

import numpy as np
from dm_control import mjcf

from umiable_bench import geometry as geo
from umiable_bench.scene import Arena, body_id, free_joint_addr, geom_id, in_contact
from umiable_bench.task import InitialState, Task
from umiable_bench.tasks.common import R_DOWN, rot_z

PEG_HALF_WIDTH = 0.005  # 1 cm square
PEG_HALF_LENGTH = 0.04
HOLE_HALF_WIDTH = 0.01  # 2 cm square
BLOCK_HALF_WIDTH = 0.06
BLOCK_HEIGHT = 0.05
INSERT_DEPTH = 0.02  # peg tip this far below the block top counts as inserted
PEG_GRIP_OFFSET = 0.005  # peg centre this far beyond the tcp along the tcp z axis


def peg_model() -> mjcf.RootElement:
    root = mjcf.RootElement(model="peg")
    body = root.worldbody.add("body", name="body")
    body.add("geom", name="geom", type="box", size=[PEG_HALF_WIDTH, PEG_HALF_WIDTH, PEG_HALF_LENGTH],
             mass=0.05, rgba=[0.9, 0.7, 0.1, 1], friction=[0.8, 0.02, 0.0001], condim=4)
    body.add("site", name="tip", pos=[0, 0, -PEG_HALF_LENGTH], size=[0.003], group=3)
    return root


def hole_block_model() -> mjcf.RootElement:
    """A block with a square blind hole, built from four walls and a floor."""
    root = mjcf.RootElement(model="hole_block")
    body = root.worldbody.add("body", name="body")
    a, h, B = HOLE_HALF_WIDTH, BLOCK_HEIGHT, BLOCK_HALF_WIDTH
    w = (B - a) / 2  # half thickness of a wall
    rgba = [0.35, 0.6, 0.35, 1]
    body.add("geom", name="floor", type="box", size=[B, B, 0.005], pos=[0, 0, 0.005], rgba=rgba)
    for name, pos, size in [
        ("wall_px", [a + w, 0, h / 2], [w, B, h / 2]),
        ("wall_nx", [-a - w, 0, h / 2], [w, B, h / 2]),
        ("wall_py", [0, a + w, h / 2], [a, w, h / 2]),
        ("wall_ny", [0, -a - w, h / 2], [a, w, h / 2]),
    ]:
        body.add("geom", name=name, type="box", size=size, pos=pos, rgba=rgba, friction=[0.6, 0.01, 0.0001])
    body.add("site", name="hole_top", pos=[0, 0, h], size=[0.004], group=3)
    return root


class PegInHole(Task):
    name = "PegInHole"
    time_limit = 50.0
    keypoint_names = ("peg_tip", "peg_top", "hole_top", "hole_bottom")
    hole_nominal = np.array([0.05, 0.0])
    hole_range = np.array([0.12, 0.3])  # +- x, y (the release: y +-0.3, x fixed)

    # the module constants the props and the success test are built from, by name: the
    # records' configuration hash reads them (Task.provenance_config)
    provenance_constants = (
        "PEG_HALF_WIDTH", "PEG_HALF_LENGTH", "HOLE_HALF_WIDTH", "BLOCK_HALF_WIDTH", "BLOCK_HEIGHT",
        "INSERT_DEPTH", "PEG_GRIP_OFFSET", "R_DOWN")

    def build(self, arena: Arena) -> None:
        self._top = arena.table_top_z
        self._peg = peg_model()
        arena.add_prop(self._peg, pos=(0, 0, 1.2), free=True)
        self._block = hole_block_model()
        arena.add_prop(self._block, pos=(0.05, 0, self._top))

    def bind(self, model, data, gripper_geoms) -> None:
        super().bind(model, data, gripper_geoms)
        self.peg_body = body_id(model, self._peg.find("body", "body"))
        self.peg_geom = geom_id(model, self._peg.find("geom", "geom").full_identifier)
        self.peg_qadr, self.peg_dadr = free_joint_addr(model, self.peg_body)
        self.block_body = body_id(model, self._block.find("body", "body"))
        self.block_frame = model.body_parentid[self.block_body]

    def draw_hole_position(self, rng: np.random.Generator) -> np.ndarray:
        """The hole block's xy, uniform within ``hole_nominal +- hole_range``."""
        return self.hole_nominal + rng.uniform(-1, 1, 2) * self.hole_range

    def reset(self, model, data, rng) -> InitialState:
        xy = self.draw_hole_position(rng)
        model.body_pos[self.block_frame] = [xy[0], xy[1], self._top]
        p0 = np.array([-0.12, 0.0, self._top + 0.3]) + rng.uniform(-0.04, 0.04, 3)
        R0 = rot_z(rng.uniform(-0.3, 0.3)) @ R_DOWN
        # the peg is placed between the fingers in after_robot_reset; start half closed on it
        return InitialState(geo.make_pose(p0, R0), 2 * PEG_HALF_WIDTH, grip_command=0.0)

    def after_robot_reset(self, model, data, T_tcp) -> None:
        # Peg axis along the tcp z axis, its centre just past the tcp: most of it sticks out
        # beyond the fingertips, as a held peg does.
        p = T_tcp[:3, 3] + T_tcp[:3, 2] * PEG_GRIP_OFFSET
        R = T_tcp[:3, :3] @ np.diag([1.0, -1.0, -1.0])  # peg +z points back toward the palm
        data.qpos[self.peg_qadr:self.peg_qadr + 3] = p
        data.qpos[self.peg_qadr + 3:self.peg_qadr + 7] = geo.mat_to_quat(R)
        data.qvel[self.peg_dadr:self.peg_dadr + 6] = 0.0

    def peg_tip(self, data) -> np.ndarray:
        R = data.xmat[self.peg_body].reshape(3, 3)
        return data.xpos[self.peg_body] - R[:, 2] * PEG_HALF_LENGTH

    def hole_top(self, data) -> np.ndarray:
        return data.xpos[self.block_body] + np.array([0, 0, BLOCK_HEIGHT])

    def keypoints(self, model, data) -> np.ndarray:
        R = data.xmat[self.peg_body].reshape(3, 3)
        c = data.xpos[self.peg_body]
        top = self.hole_top(data)
        return np.stack([c - R[:, 2] * PEG_HALF_LENGTH, c + R[:, 2] * PEG_HALF_LENGTH, top,
                         top - np.array([0, 0, BLOCK_HEIGHT - 0.01])])

    def success(self, model, data) -> bool:
        # tip inside the hole's square footprint (the walls make any deeper pose an insertion).
        # In scalars (checked every 0.1 s): peg_tip's and hole_top's entries, each the same
        # rounded operations as the arrays', and the comparisons np.abs(tip - top) <= w makes
        cx, cy, cz = data.xpos[self.peg_body].tolist()
        R = data.xmat[self.peg_body].tolist()  # row-major: the peg's z axis is R[2], R[5], R[8]
        bx, by, bz = data.xpos[self.block_body].tolist()
        tip = (cx - R[2] * PEG_HALF_LENGTH, cy - R[5] * PEG_HALF_LENGTH, cz - R[8] * PEG_HALF_LENGTH)
        top = (bx + 0.0, by + 0.0, bz + BLOCK_HEIGHT)
        inside = abs(tip[0] - top[0]) <= HOLE_HALF_WIDTH and abs(tip[1] - top[1]) <= HOLE_HALF_WIDTH
        return inside and tip[2] <= top[2] - INSERT_DEPTH

    def carried(self) -> tuple[str, int]:
        return "peg", self.peg_geom

    def state_summary(self, model, data) -> dict[str, float]:
        tip, top = self.peg_tip(data), self.hole_top(data)
        return {"peg_to_hole_xy": float(np.linalg.norm(tip[:2] - top[:2])),
                "peg_depth": float(top[2] - tip[2]),
                "peg_held": float(in_contact(model, data, self.gripper_geoms, [self.peg_geom]))}
