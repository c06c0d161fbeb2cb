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
from dm_control import mjcf

from umiable_bench import geometry as geo
from umiable_bench.embodiment import Embodiment, check_gradient_mode
from umiable_bench.embodiments.box_qp import check_solver
from umiable_bench.embodiments.ur10e import cost_kernels, ik_kernels, servo_kernels
from umiable_bench.embodiments.gripper import TCP_OFFSET
from umiable_bench.embodiments.ur10e.ik import IKConfig, VelocityLimitedIK
from umiable_bench.embodiments.kinematics import PinocchioArm, model_from_mjcf_string
from umiable_bench.reference import CONTROL_DT, POLICY_DT, Reference
from umiable_bench.scene import Arena, actuator_id, joint_id

ASSET = Path(__file__).parent / "assets" / "ur10e.xml"
JOINTS = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
# datasheet joint speed limits: base and shoulder 120 deg/s, elbow and wrists 180 deg/s
QD_MAX = np.deg2rad([120.0, 120.0, 180.0, 180.0, 180.0, 180.0])
# joint accelerations the controller plans within (rad/s^2). The datasheet gives none; these
# are about half of what the rated torques (330, 330, 150, 56, 56, 56 N m) give the arm at
# the tasks' postures (tau_i / M_ii: base 49-92, shoulder 44-70, elbow 55-68, wrists > 500),
# so the joint motors can always follow the planned motion: full base speed in 0.1 s.
QDD_MAX = np.array([10.0, 10.0, 15.0, 40.0, 40.0, 40.0])
# the joint servos: a position gain (1/s) on the commanded path, which the velocity servos'
# 2-4 ms time constants keep well damped, and a rate limit on the speed command (twice the
# planned acceleration: the tick's step of speed is reached within half a tick), so the motors
# need at most about 2 M_ii QDD_MAX (<= 70% of the rated torques) and never saturate: a
# saturated servo is explicit in MuJoCo's implicit integrator and would ring.
SERVO_GAIN = 60.0
SERVO_ACCEL = 2.0 * QDD_MAX
# the safety system's joint speed monitor (as a UR's "joint speed" safety limit): a joint that
# something else drives past 1.01 x its datasheet speed (the arm jammed against the scene,
# its stronger joints forcing a weaker one) is a protective stop: every drive brakes and the
# episode ends as a failure. The controller itself never commands more than the datasheet.
PROTECTIVE_STOP_SPEED = 1.01
# the IK plans within 99% of the datasheet speeds: the joints' coupling overshoots a planned
# speed by up to ~1.2% (wrist_1, whose axis is parallel to the shoulder's and elbow's), and
# the servos keep 1% to correct the path
PLAN_SPEED = 0.99
SERVO_SPEED = 0.995  # the servos' own speed clip: half the margin left for path corrections
_SERVO_LIMIT = SERVO_SPEED * QD_MAX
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
# PickAndPlace: with the release's +-15 cm the can's and the bowl's far corners (x +0.15,
# y -+0.35) are 1.06 m from the base axis at x = -0.85; tool down at a top grasp's height (tcp
# 8.5-10 cm above the table) the arm reaches 1.065-1.07 m. From -0.9 (1.11 m) it straightened
# its elbow 7-9 mm short of the grasp and the can slipped out (0/13 top grasps there).
BASE_PLACEMENT: dict[str, tuple[float, float, float]] = {
    "OpenAndRetrieve": (-0.95, -0.05, 0.3),
    "PegInHole": (-0.75, 0.0, 0.3),
    "RotateValve": (-0.75, 0.0, 0.3),
    "PickAndPlace": (-0.85, 0.0, 0.3),
}
DEFAULT_BASE = (-0.8, 0.0, 0.3)
SUBSTEPS = int(round(POLICY_DT / CONTROL_DT))  # control ticks per waypoint


class UR10e(Embodiment):
    name = "UR10e"
    gradient_by = "adjoint"

    def __init__(self, ik_config: IKConfig | None = None, base_placement: dict | None = None,
                 cost_qp: str = "active_set") -> None:
        super().__init__()
        self.ik_config = ik_config or IKConfig()
        self.base_placement = dict(BASE_PLACEMENT if base_placement is None else base_placement)
        # the tracking cost's QPs (one per 50 Hz step of its rollout): "active_set" (the
        # compiled rollout, each step started from the last one's active set) or "proxsuite"
        # (the library solves each step, its active set polished to the exact solution): the
        # same exact solution, held to each other within a tolerance in the tests
        self.cost_qp = check_solver(cost_qp, "cost_qp")

    def provenance_config(self) -> dict[str, Any]:
        """The arm's MJCF, its datasheet limits and servo constants, the postures and the base's
        placement, with the IK's configuration (the base class's part)."""
        return {**super().provenance_config(), "asset": ASSET, "cost_qp": self.cost_qp,
                "constants": {"QD_MAX": QD_MAX, "QDD_MAX": QDD_MAX, "SERVO_GAIN": SERVO_GAIN,
                              "SERVO_ACCEL": SERVO_ACCEL, "PROTECTIVE_STOP_SPEED": PROTECTIVE_STOP_SPEED,
                              "PLAN_SPEED": PLAN_SPEED, "SERVO_SPEED": SERVO_SPEED, "Q_HOME": Q_HOME,
                              "HOME_POSTURE": HOME_POSTURE, "BASE_YAW": BASE_YAW, "DEFAULT_BASE": DEFAULT_BASE}}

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
        self.ik = VelocityLimitedIK(self.arm, PLAN_SPEED * QD_MAX, QDD_MAX, self.ik_config, q_posture=self.q_home)
        x, y, h = self.base_placement.get(task_name, DEFAULT_BASE)
        z = arena.table_top_z + h
        self.T_world_base = geo.make_pose(np.array([x, y, z]), geo.rot_z(BASE_YAW))
        self.T_base_world = geo.pose_inv(self.T_world_base)
        arena.root.worldbody.add("geom", name="ur10e_pedestal", type="box", size=[0.1, 0.1, z / 2],
                                 pos=[x, y, z / 2], rgba=[0.3, 0.3, 0.32, 1])
        arena.attach_robot(robot, pos=(x, y, z), quat=geo.mat_to_quat(geo.rot_z(BASE_YAW)))
        self.robot = robot

    def bind(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        super().bind(model, data)
        r = self.robot
        jids = [joint_id(model, r.find("joint", n).full_identifier) for n in JOINTS]
        self.qadr = np.array([model.jnt_qposadr[j] for j in jids])
        self.dadr = np.array([model.jnt_dofadr[j] for j in jids])
        self.act_v = np.array([actuator_id(model, r.find("actuator", f"{n}_v").full_identifier) for n in JOINTS])
        # the drives compensate the joints' viscous friction: a command c scaled by
        # (kv + b) / kv settles the joint at exactly c (with b the joint damping)
        kv = -model.actuator_biasprm[self.act_v, 2]
        self._friction_comp = (kv + model.dof_damping[self.dadr]) / kv
        # the largest speed error a drive acts on: beyond it the motor would saturate
        self._servo_span = 0.999 * model.actuator_forcerange[self.act_v, 1] / kv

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
        data.ctrl[self.act_v] = 0.0
        # the controller's state: the commanded joint path and its speed (as a UR's servoj
        # target), and where the servo interpolates it within the current tick
        self.q_cmd, self.v_cmd = q.copy(), np.zeros(len(JOINTS))
        self._tick_start, self._tick_dq, self._substep = q.copy(), np.zeros(len(JOINTS)), 0
        self._servo_cmd = np.zeros(len(JOINTS))
        self._protective_stop: str | None = None
        self._servo_state = np.zeros(2)  # the servo kernel's substep and stop flag
        self._ik_args, self._tick_out = self.ik.kernel_args(CONTROL_DT), np.zeros(2)

    def control(self, model, data, ref: Reference, t: float) -> dict[str, Any]:
        """One 50 Hz IK-QP step on the commanded joint path ``(q_cmd, v_cmd)``.

        The IK plans the commanded path within the datasheet speeds and the acceleration
        limits; the joint servos (:meth:`physics_step`) make the arm follow it. Planning on
        the commanded path, not the measured joints, is what a UR's ``servoj`` does, and it
        makes :meth:`tracking_cost`'s rollout of the same controller the arm's future."""
        p, R = ref.pose_at(t + CONTROL_DT)
        Tb = self.T_base_world
        p_b, R_b = Tb[:3, :3] @ p + Tb[:3, 3], Tb[:3, :3] @ R
        ik = self.ik
        # the common tick in one call (ik_kernels.control_tick): the IK step from the last
        # tick's active set, as control_step takes it, and what follows below
        n = len(JOINTS)
        q_next, v_next, tick_dq, out = np.empty(n), np.empty(n), np.empty(n), self._tick_out
        active = np.zeros((1, n), np.int64) if ik._active is None else np.array(ik._active, dtype=np.int64)
        if ik_kernels.control_tick(self.q_cmd, self.v_cmd, CONTROL_DT, p_b, R_b, *self._ik_args, active,
                             ik._active is not None, data.qpos, self.qadr, q_next, v_next, tick_dq, out) == 1:
            ik._active = active
            # q_cmd is replaced, never written: it is the tick's start as it stands
            self._tick_start, self._tick_dq, self._substep = self.q_cmd, tick_dq, 0
            self.q_cmd, self.v_cmd = q_next, v_next
            return _ok_status(out[0], out[1])
        # the kernel declined (a solver that does not settle, a non-finite input): the step's
        # ProxSuite-guessed solve, or its hold
        dq, status = ik.control_step(self.q_cmd, self.v_cmd, p_b, R_b, CONTROL_DT, "active_set")
        self._tick_start, self._tick_dq, self._substep = self.q_cmd.copy(), dq, 0
        self.q_cmd = self.q_cmd + dq
        self.v_cmd = dq / CONTROL_DT
        status["following_error"] = float(np.max(np.abs(self._tick_start - data.qpos[self.qadr])))
        return status

    def physics_step(self, model, data, nstep: int) -> None:
        """The joint servos at the physics rate (a UR's joint controllers run at 500 Hz):
        each joint's speed command is the path's speed plus a position correction toward
        the path (interpolated linearly within the tick), clipped to the datasheet speed;
        the velocity actuator tracks it without overshoot, so no joint ever moves faster
        than its datasheet speed (``servo_kernels.servo``, one call per physics step)."""
        h = model.opt.timestep
        state = self._servo_state
        state[0] = self._substep
        state[1] = -1.0 if self._protective_stop is None else 1.0
        args = (data.qpos, data.qvel, data.ctrl, self.qadr, self.dadr, self.act_v, self._tick_start, self._tick_dq,
                self.v_cmd, self._servo_cmd, self._friction_comp, self._servo_span, _SERVO_LIMIT, SERVO_ACCEL,
                SERVO_GAIN, h, int(round(CONTROL_DT / h)), state)
        servo, monitor, mj_step = servo_kernels.servo, servo_kernels.speed_monitor, mujoco.mj_step
        qvel, dadr = args[1], self.dadr
        for _ in range(nstep):
            servo(*args)
            mj_step(model, data)
            if self._protective_stop is None:
                j = monitor(qvel, dadr, QD_MAX, PROTECTIVE_STOP_SPEED)
                if j >= 0:
                    self._protective_stop = _stop_message(j, abs(qvel[dadr[j]]) / QD_MAX[j], data.time)
                    state[1] = 1.0
        self._substep = int(state[0])

    def failure(self, model, data) -> str | None:
        return self._protective_stop

    # ------------------------------------------------------------------ L_track
    def tracking_cost_grad(self, model, data, actions: np.ndarray, gradient: str = "exact"
                            ) -> tuple[np.ndarray, np.ndarray]:
        """``L_track`` of env actions ``(B, 16, 10)`` (float64, relative to the measured tcp
        pose, as ``step`` reads them) and its exact gradient with respect to them: the 50 Hz
        controller rolled from its current state (``q_cmd``, ``v_cmd``) over the action on the
        reference the env builds from it (``ik.rollout``, its QPs solved by :attr:`cost_qp`),
        the cost summed at the 16 waypoints, and the rollout's adjoint through the QPs' active
        sets and the slerp-sampled reference (the compiled pieces of ``cost_kernels``;
        ``gradient="frozen"``: the prediction held fixed). Returns ``(cost (B,), d cost /
        d actions (B, 16, 10))``; the width column's gradient is zero. Its torch twin, autograd
        through the same rollout, is
        ``tests/oracles/ur10e_cost.py``."""
        check_gradient_mode(gradient)
        a, R0, ref, tape, (cost, knots, x_bar, R_bar, P_bar, Om) = self._cost_forward(data, actions)
        p_fine, R_fine, P, RW, cols, dd, nss, phi, Ds = ref
        if gradient == "exact":
            pf_bar, Rf_bar = self.ik.rollout_vjp(tape, x_bar, R_bar)
            cost_kernels.reference_vjp(pf_bar, Rf_bar, R_fine, phi, Ds, SUBSTEPS, P_bar, Om)
        a_bar = np.empty_like(a)
        cost_kernels.actions_vjp(a, R0, cols, dd, nss, P_bar, Om, a_bar)
        return cost, a_bar

    def tracking_cost_knots(self, model, data, actions: np.ndarray) -> np.ndarray:
        """The cost's terms at the 16 waypoints, ``(B, 16)`` (:meth:`tracking_cost_grad`'s
        forward pass; they add up to its cost)."""
        *_, (_, knots, *_) = self._cost_forward(data, actions)
        return knots

    @property
    def knot_weights(self) -> np.ndarray:
        w = self.ik_config.cost_rotation_weight
        return np.array([1.0, 1.0, 1.0, w, w, w])

    def _cost_forward(self, data, actions: np.ndarray):
        """The cost's forward pass: the actions (float64), the tcp's rotation, the sampled
        reference (``cost_kernels.sample_reference``), the rollout's tape and the cost with its
        terms and the cotangents at the waypoints (``cost_kernels.waypoint_cost``)."""
        a = np.ascontiguousarray(actions, dtype=np.float64)
        x, R, _ = self.arm.fk_jacobian_compiled(data.qpos[self.qadr])
        ref = cost_kernels.sample_reference(a, R[0], x[0], SUBSTEPS)
        B, n = a.shape[0], self.arm.n
        xs, _, tape = self.ik.rollout(np.broadcast_to(self.q_cmd, (B, n)), np.broadcast_to(self.v_cmd, (B, n)),
                                      ref[0], ref[1], CONTROL_DT, solver=self.cost_qp)
        cost, knots = np.empty(B), np.empty(a.shape[:2])
        bars = cost_kernels.waypoint_cost(xs, tape.R_next, ref[2], ref[3], SUBSTEPS,
                                          self.ik_config.cost_rotation_weight, cost, knots)
        return a, R[0], ref, tape, (cost, knots, *bars)


def _ok_status(saturated: float, follow: float) -> dict[str, Any]:
    """A tick's status where the IK step was taken in one call (``ik_kernels.control_tick``'s
    ``out``): the joints at a bound of the step and the following error."""
    return {"status": "ok", "saturated_joints": int(saturated), "following_error": float(follow)}


def _stop_message(joint: int, ratio: float, t: float) -> str:
    return f"protective stop: {JOINTS[joint]} driven to {ratio:.3f} x its datasheet speed at t = {t:.3f} s"
