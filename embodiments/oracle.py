"""Oracle: the bare gripper on a stiff mocap weld, the paper's perfect flying gripper.

It tracks any reference (to within the weld's few-millimetre compliance under contact) and
its tracking cost is identically zero, so ``grad L_track = 0`` and EADP reduces to DP.
"""
from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

from umiable_bench import geometry as geo
from umiable_bench.embodiment import Embodiment, check_gradient_mode
from umiable_bench.embodiments.gripper import TCP_OFFSET
from umiable_bench.reference import CONTROL_DT, Reference
from umiable_bench.scene import Arena, free_joint_addr

class Oracle(Embodiment):
    name = "Oracle"
    gradient_by = "adjoint"

    def build(self, arena: Arena, task_name: str) -> None:
        frame = arena.attach_robot(self.gripper.mjcf_model, pos=(0, 0, 1.5), free=True)
        self._mocap = arena.root.worldbody.add("body", name="oracle_target", mocap=True, pos=[0, 0, 1.5])
        self.hold(arena, frame)

    def hold(self, arena: Arena, frame) -> None:
        """What holds the gripper's mount (attached at ``frame``) to the mocap target ``self._mocap``.
        Here a weld: relpose pins the mount to the mocap frame exactly; solref at twice the
        timestep is as stiff as the 2 ms integrator allows."""
        arena.root.equality.add("weld", name="oracle_weld", body1=self._mocap, body2=frame,
                                relpose=[0, 0, 0, 1, 0, 0, 0], solref=[0.004, 1], solimp=[0.99, 0.999, 0.001])

    def bind(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        super().bind(model, data)
        self._mocap_id = int(model.body_mocapid[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "oracle_target")])
        self._qadr, self._dadr = free_joint_addr(model, self.gripper.mount_body)
        self._grid_ref: Reference | None = None  # the reference whose grid targets are kept

    @staticmethod
    def _mount_position(p: np.ndarray, R: np.ndarray) -> np.ndarray:
        """The mount has the tcp's rotation, offset back along the tcp's z axis (of a pose
        ``(3,), (3, 3)`` or of each of ``(n, 3), (n, 3, 3)``)."""
        return p - R[..., :, 2] * TCP_OFFSET[2]

    def _set_target(self, data: mujoco.MjData, p: np.ndarray, R: np.ndarray,
                    quat: np.ndarray | None = None) -> None:
        data.mocap_pos[self._mocap_id] = self._mount_position(p, R)
        data.mocap_quat[self._mocap_id] = geo.mat_to_quat(R) if quat is None else quat

    def reset(self, model, data, T_ee, rng) -> None:
        p, R = T_ee[:3, 3], T_ee[:3, :3]
        data.qpos[self._qadr:self._qadr + 3] = self._mount_position(p, R)
        data.qpos[self._qadr + 3:self._qadr + 7] = geo.mat_to_quat(R)
        data.qvel[self._dadr:self._dadr + 6] = 0.0
        self._set_target(data, T_ee[:3, 3], T_ee[:3, :3])

    def control(self, model, data, ref: Reference, t: float) -> dict[str, Any]:
        k = ref.grid_index(t + CONTROL_DT)
        if k is None:
            p, R = ref.pose_at(t + CONTROL_DT)
            self._set_target(data, p, R, ref.quat_at(t + CONTROL_DT))
            return {"status": "ok"}
        if ref is not self._grid_ref:  # the mount's targets on the reference's 50 Hz grid, once
            self._grid_ref = ref
            self._grid_mount = self._mount_position(ref.grid_positions, ref.grid_rotations)
        data.mocap_pos[self._mocap_id] = self._grid_mount[k]
        data.mocap_quat[self._mocap_id] = ref.grid_quats[k]
        return {"status": "ok"}

    def tracking_cost_grad(self, model, data, actions: np.ndarray, gradient: str = "exact"
                           ) -> tuple[np.ndarray, np.ndarray]:
        """Zero and a zero gradient: the Oracle follows any reference (guidance's step on it is
        exactly zero, and EADP is DP)."""
        check_gradient_mode(gradient)
        return np.zeros(actions.shape[0]), np.zeros_like(actions)

    def tracking_cost_knots(self, model, data, actions: np.ndarray) -> np.ndarray:
        return np.zeros(actions.shape[:2])

    @property
    def knot_weights(self) -> np.ndarray:
        return np.zeros(6)
