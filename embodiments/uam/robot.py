"""UAM and UAMDisturbed: the hexarotor aerial manipulator with its whole-body MPC.

The MPC (``embodiments/uam/mpc.py``) runs at 50 Hz on a 0.64 s horizon (16 knots at 0.04 s:
the anchor's horizon on a coarser grid, so one solve fits well inside the 20 ms tick), is
solved exactly on its stages (``tick_qp="riccati"``, ``mpc_kernels.tick``: the model, the
stage costs and a Riccati active-set solve in one compiled call; ``"exact"`` condenses it and
solves the dense QP, ``box_qp.ExactBoxQP``; ``"proxsuite"`` runs ProxSuite warm-started to
1e-6, the tick's earlier solver), and commands the body wrench and
the arm's joint targets; the body wrench reaches the airframe through the rotors' 30 ms
lag, which the MPC's model has (``model.py``, with the arm's momentum coupling to the
airframe). ``tracking_cost`` solves the same MPC over the action's 1.6 s horizon from the
measured state and returns Eq. 12 on its predicted trajectory at every waypoint (16 knots at
0.1 s, each input held for two knots: an 80-variable QP whose cost sees all 16 waypoints),
shifted by what the robot's estimate of the external wrench on its base (a first-order
observer on its own state history, :attr:`UAM.wrench_estimate`: a payload's weight, contact,
wind) will push the closed loop (``mpc_kernels.wrench_sag``). The plan stays blind to that
wrench, as the controller that executes it is, so the shift is a constant of the state: the
cost's gradient is the plan's, exact, with the shift in its residuals.

UAMDisturbed adds a force on the base that the MPC's model lacks (the controller never sees
it; the tracking cost sees the robot's own estimate of it): per axis a target drawn
uniformly in +-F every 0.8 s, followed with a first-order filter (alpha = 0.02 per 20 ms),
with F per task (calibrated so hovering near a still target gives about 3 cm mean EE error:
23 N for every task).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import mujoco
import numpy as np
from dm_control import mjcf

from umiable_bench import geometry as geo
from umiable_bench.embodiment import Embodiment, check_gradient_mode
from umiable_bench.embodiments.uam import cost_kernels, model_kernels, mpc_kernels
from umiable_bench.embodiments.box_qp import FREE, ExactBoxQP, check_solver, cholesky_factor, solve_box_qp
from umiable_bench.embodiments.proxsuite_qp import ProxsuiteBoxQP
from umiable_bench.embodiments.gripper import TCP_OFFSET
from umiable_bench.embodiments.kinematics import PinocchioArm, model_from_mjcf_string
from umiable_bench.embodiments.uam.lqr_kernels import OK as LQR_OK
from umiable_bench.embodiments.uam.mpc import MPCConfig, MPCProblem
from umiable_bench.embodiments.uam.model import GRAVITY, LINEARIZE_EPS, MAX_SUBSTEP, NU, State, UAMDynamics
from umiable_bench.embodiments.uam.observer import OBSERVER_GAIN, WrenchObserver
from umiable_bench.reference import CONTROL_DT, POLICY_DT, Reference
from umiable_bench.scene import Arena, actuator_id, body_id, free_joint_addr, joint_id

ASSET = Path(__file__).parent / "assets" / "uam.xml"
ARM_JOINTS = ("pitch1", "pitch2", "pitch3", "roll")
WRENCH = ("fx", "fy", "fz", "tx", "ty", "tz")
# tool pointing down with the airframe level: pitch1 - pitch2 + pitch3 = pi / 2
THETA_DOWN = np.array([np.deg2rad(80.0), np.deg2rad(20.0), np.deg2rad(30.0), 0.0])
CONTROL_CONFIG = MPCConfig(horizon=16, dt=0.04)
COST_CONFIG = MPCConfig(horizon=16, dt=0.1, input_block=2)
ARENA_LIMIT = 4.0  # m from the origin
_ARENA_SCREEN = (0.999 * ARENA_LIMIT) ** 2
COMMAND_DECIMALS = 6  # the MPC's command is rounded to 1e-6 (see UAM.control)
TICK_QPS = ("riccati", "exact", "proxsuite")
TICK_TOL, TICK_PDAS_ITER = 1e-12, 8  # the tick's KKT tolerance and all-at-once active-set passes
# UAMDisturbed: per-task force range (N). The anchors (peg 10, pick and cabinet 8, valve 4 N)
# gave 0.3-0.8 cm of hover error with this MPC; calibrated to the ~3 cm hardware figure
# (benchmarks/calibrate_disturbance.py: 20 N 2.65 cm, 24 N 3.12 cm, with the rotor lag), the
# hover error does not depend on the task, so one range serves all (tests hold it to 2-4 cm).
# A task without an entry is an error, never a silent default.
DISTURBANCE_RANGE = {"PegInHole": 23.0, "PickAndPlace": 23.0, "OpenAndRetrieve": 23.0, "RotateValve": 23.0}
DISTURBANCE_PERIOD = 0.8
DISTURBANCE_ALPHA = 0.02


class UAM(Embodiment):
    name = "UAM"
    gradient_by = "adjoint"

    def __init__(self, control_config: MPCConfig = CONTROL_CONFIG, cost_config: MPCConfig = COST_CONFIG,
                 tick_qp: str | None = None, cost_qp: str = "active_set") -> None:
        super().__init__()
        self.control_config = control_config
        self.cost_config = cost_config
        # the 50 Hz tick's QP solver, all but ProxSuite exact (no tolerance, the same bits for
        # the same QP): "riccati" (on the horizon's stages, one compiled call: mpc_kernels.tick),
        # "exact" (condensed, box_qp.ExactBoxQP) or "proxsuite" (the library's solver,
        # warm-started to 1e-6: the user's choice, held to the default within a tolerance in
        # the tests); None: riccati (exact for a blocked horizon, which the stage-wise solve
        # does not handle)
        if tick_qp is None:
            tick_qp = "riccati" if control_config.input_block == 1 else "exact"
        if tick_qp not in TICK_QPS:
            raise ValueError(f"tick_qp must be one of {TICK_QPS}, got {tick_qp!r}")
        if tick_qp == "riccati" and control_config.input_block != 1:
            raise ValueError(f"tick_qp='riccati' needs one knot per input, got input_block "
                             f"{control_config.input_block}; use tick_qp='exact'")
        self.tick_qp = tick_qp
        if abs(cost_config.dt / CONTROL_DT - round(cost_config.dt / CONTROL_DT)) > 1e-9:
            raise ValueError(f"cost_config.dt must be a multiple of the {CONTROL_DT} s control tick (the cost's "
                             f"knots read the closed loop there), got {cost_config.dt}")
        # the tracking cost's QP: "active_set" (box_qp.solve_box_qp from H's one factor) or
        # "proxsuite" (the library solves it, its active set polished to the exact solution):
        # the same exact solution, held to each other within a tolerance in the tests
        self.cost_qp = check_solver(cost_qp, "cost_qp")
        self._cost_proxsuite: ProxsuiteBoxQP | None = None  # made at its first QP, warm-started after

    # ------------------------------------------------------------------ model
    def provenance_config(self) -> dict[str, Any]:
        """The airframe's MJCF (its masses, rotors and arm), the MPC's and the cost's
        configurations (the base class's part), the tick's solver and its constants."""
        return {**super().provenance_config(), "asset": ASSET, "tick_qp": self.tick_qp,
                "cost_qp": self.cost_qp,
                "constants": {"THETA_DOWN": THETA_DOWN, "ARENA_LIMIT": ARENA_LIMIT,
                              "COMMAND_DECIMALS": COMMAND_DECIMALS, "TICK_TOL": TICK_TOL,
                              "TICK_PDAS_ITER": TICK_PDAS_ITER, "LINEARIZE_EPS": LINEARIZE_EPS,
                              "OBSERVER_GAIN": OBSERVER_GAIN,
                              "GRAVITY": GRAVITY, "MAX_SUBSTEP": MAX_SUBSTEP}}

    def build(self, arena: Arena, task_name: str) -> None:
        robot = mjcf.from_path(str(ASSET))
        robot.find("site", "flange").attach(self.gripper.mjcf_model)
        xml = robot.to_xml_string()
        # Pinocchio on the UAM's own MJCF: fixed base for the arm's kinematics (in the body
        # frame), free-flyer root for the rigid-body terms.
        self.arm = PinocchioArm(model_from_mjcf_string(xml), "umi_gripper/mount", TCP_OFFSET)
        ff = model_from_mjcf_string(xml, free_flyer=True)
        arm_idx = np.array([ff.joints[ff.getJointId(n)].idx_q for n in ARM_JOINTS])
        ranges = [robot.find("joint", n).range for n in ARM_JOINTS]
        self.theta_lo = np.array([r[0] for r in ranges])
        self.theta_hi = np.array([r[1] for r in ranges])
        kp = np.array([_servo_gain(robot, n, "kp") for n in ARM_JOINTS])
        kv = np.array([_servo_gain(robot, n, "kv") for n in ARM_JOINTS])
        wr = [robot.find("actuator", n).ctrlrange for n in WRENCH]
        rotor_tau = {float(robot.find("actuator", n).dynprm[0]) for n in WRENCH}
        if len(rotor_tau) != 1:
            raise ValueError(f"the wrench actuators need one rotor time constant, got {sorted(rotor_tau)}")
        self.dyn = UAMDynamics(ff, arm_idx, servo_tau=kv / kp, rotor_tau=rotor_tau.pop())
        self.u_lb = np.concatenate([[r[0] for r in wr], self.theta_lo])
        self.u_ub = np.concatenate([[r[1] for r in wr], self.theta_hi])
        self.task_name = task_name
        self.robot = robot
        arena.attach_robot(robot, pos=(-0.5, 0.0, 1.5), free=True)
        # what mpc_kernels.tick reads that the robot fixes, and its buffers (the results are
        # copied out: u_seq = u_bar + round(du) is a new array)
        cfg = self.control_config
        self._tick_config = mpc_kernels.TickConfig(float(cfg.dt), self.dyn.substeps(cfg.dt), LINEARIZE_EPS,
                                                   *MPCProblem.weights(cfg), self.u_lb, self.u_ub, TICK_TOL,
                                                   TICK_PDAS_ITER, 10.0 ** COMMAND_DECIMALS)
        self._tick_buffers = (np.empty(model_kernels.NS), np.empty(NU), np.empty((cfg.n_inputs, NU)))
        # tick_command's: the knots it reads from the grid and the input sequence it makes
        self._knot_buffers = (np.empty((cfg.horizon, 3)), np.empty((cfg.horizon, 3, 3)))
        self._u_seq = np.empty((cfg.n_inputs, NU))
        self._qp = self._control_qp()
        self._prev: np.ndarray | None = None  # previous solution, absolute inputs (blocks, 10)
        self._cost_cache: dict | None = None
        self.observer = WrenchObserver(CONTROL_DT, UAMDynamics.substeps(CONTROL_DT))

    def bind(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        super().bind(model, data)
        r = self.robot
        self.base_body = body_id(model, r.find("body", "base"))
        self.base_qadr, self.base_dadr = free_joint_addr(model, self.base_body)
        self.arm_qadr = np.array([model.jnt_qposadr[joint_id(model, r.find("joint", n).full_identifier)]
                                  for n in ARM_JOINTS])
        self.arm_dadr = np.array([model.jnt_dofadr[joint_id(model, r.find("joint", n).full_identifier)]
                                  for n in ARM_JOINTS])
        self.act_wrench = np.array([actuator_id(model, r.find("actuator", n).full_identifier) for n in WRENCH])
        self.wrench_actadr = model.actuator_actadr[self.act_wrench].copy()
        if np.any(self.wrench_actadr < 0):
            raise RuntimeError("the UAM's wrench actuators must have rotor (filter) dynamics")
        self.act_arm = np.array([actuator_id(model, r.find("actuator", n).full_identifier) for n in ARM_JOINTS])

    # ------------------------------------------------------------------ state
    def measured_state(self, data: mujoco.MjData) -> State:
        """The MPC's state read from MuJoCo's (``model_kernels.measured_state``): base position,
        rotation, the locked body-frame velocity (``model.py``; MuJoCo has the linear one in
        the world frame), arm angles and the rotors' wrench; the model is left locked at the
        arm's angles."""
        s = np.empty((1, model_kernels.NS))
        self._read_state(data, s[0])
        return State.from_flat(s)

    def _read_state(self, data: mujoco.MjData, s: np.ndarray) -> None:
        """The flat state into ``s (28)``, the model locked at the arm's angles first (its
        coupling turns the joint rates into the locked velocity)."""
        self.dyn.set_configuration(data.qpos[self.arm_qadr])
        model_kernels.measured_state(data.qpos, data.qvel, data.act, self.base_qadr, self.base_dadr, self.arm_qadr,
                                     self.arm_dadr, self.wrench_actadr, self.dyn.coupling, s)

    def reset(self, model, data, T_ee, rng) -> None:
        self._qp = self._control_qp()
        self._prev = None
        self._cost_cache = None
        self.observer.reset()
        theta = THETA_DOWN.copy()
        a, R_a = self.arm.fk(theta)
        R_base = T_ee[:3, :3] @ R_a.T
        p_base = T_ee[:3, 3] - R_base @ a
        qa, da = self.base_qadr, self.base_dadr
        data.qpos[qa:qa + 3] = p_base
        data.qpos[qa + 3:qa + 7] = geo.mat_to_quat(R_base)
        data.qvel[da:da + 6] = 0.0
        data.qpos[self.arm_qadr] = theta
        data.qvel[self.arm_dadr] = 0.0
        self.dyn.set_configuration(theta)
        hover = self.dyn.hover_wrench(R_base[None])[0]
        data.ctrl[self.act_wrench] = hover
        data.act[self.wrench_actadr] = hover  # the rotors already spin at hover speed
        data.ctrl[self.act_arm] = theta
        self.theta_ref = theta

    def failure(self, model, data) -> str | None:
        p = data.qpos[self.base_qadr:self.base_qadr + 3]
        x, y, z = p.tolist()
        if x * x + y * y + z * z < _ARENA_SCREEN and z >= 0.05:
            return None  # well inside the arena (a screen: the checks below decide at the edge)
        if np.linalg.norm(p) > ARENA_LIMIT:
            return f"UAM left the arena: base at {np.round(p, 2).tolist()}"
        if p[2] < 0.05:
            return f"UAM hit the floor: base height {p[2]:.3f} m"
        return None

    # ------------------------------------------------------------------ control
    def _control_qp(self) -> ExactBoxQP | ProxsuiteBoxQP:
        n = self.control_config.n_inputs * NU
        # the stage-wise tick's active set (its guess for the next tick), and the dense
        # solver it falls back on
        self._active = np.full((self.control_config.n_inputs, NU), FREE, dtype=np.int64)
        if self.tick_qp in ("exact", "riccati"):
            return ExactBoxQP(n)
        # ProxSuite to 1e-6 (of a wrench in newtons); the equilibration of the first tick's
        # QP serves the episode (H drifts slowly), which halves the update's cost
        return ProxsuiteBoxQP(n, eps_abs=1e-6, update_preconditioner=False)

    def _problem(self, data, config: MPCConfig, rows: bool = True) -> tuple[MPCProblem, State]:
        x = self.measured_state(data)
        return MPCProblem(self.dyn, self.arm, x, config, self.theta_ref, self.u_lb, self.u_ub, rows=rows), x

    def control(self, model, data, ref: Reference, t: float) -> dict[str, Any]:
        cfg = self.control_config
        qa, da = self.base_qadr, self.base_dadr
        stages = self.tick_qp == "riccati"
        if not model_kernels.base_finite(data.qpos, data.qvel, qa, da):
            # a diverged simulation: never hand NaNs to the solver; the env ends the episode
            return {"status": "non_finite_state"}
        info: dict[str, Any] = {}
        s = self._tick_buffers[0]
        self._read_state(data, s)
        self.observer.observe(s)
        grid = ref.grid_knots(t, cfg.dt) if stages and ref.grid_finite else None
        if grid is not None:
            # the common case in one call: the knots off the grid, the tick and the command
            # (mpc_kernels.tick_command, this method's operations below one for one)
            code = self._tick_command(data, ref, *grid)
            if code == LQR_OK:
                self._prev = self._u_seq.copy()
                self._remember(data, s)
                return {"status": "ok"}
            _, u_bar, du = self._tick_buffers
            if code < 0:  # a non-finite solution (mpc_kernels.tick_command)
                raw, lb, ub, ok = du.reshape(-1), None, None, True
            else:  # the stage-wise solve did not finish: the condensed QP, solved densely
                self._active[:] = FREE
                info["lqr_fallbacks"] = 1
                p_ref, R_ref = ref.knots(t, cfg.dt, cfg.horizon)  # the kernel's knots (rare: not its buffers)
                raw, u_bar, lb, ub, ok = self._solve_condensed(data, p_ref, R_ref)
        else:
            p_ref, R_ref = ref.knots(t, cfg.dt, cfg.horizon)
            if not (np.isfinite(p_ref.sum() + R_ref.sum())  # a screen: finite sums pass
                    or (np.all(np.isfinite(p_ref)) and np.all(np.isfinite(R_ref)))):
                raise ValueError("MPC got a non-finite reference")
            if stages:
                raw, u_bar, lb, ub, ok = self._solve_stages(data, p_ref, R_ref)
                if ok is None:  # the stage-wise solve did not finish: the condensed QP, solved densely
                    info["lqr_fallbacks"] = 1
                    raw, u_bar, lb, ub, ok = self._solve_condensed(data, p_ref, R_ref)
            else:
                raw, u_bar, lb, ub, ok = self._solve_condensed(data, p_ref, R_ref)
        status = "ok"
        if ok and np.all(np.isfinite(raw)):
            # Quantised to 1e-6 (N, N m, rad). The exact solver gives the same bits for the
            # same QP on one machine; the rounding keeps the command the same where another
            # CPU rounds the solve differently (unless a value falls within that
            # rounding of an edge). ProxSuite's answer changes in its last bits from run to
            # run for identical inputs and history (7e-12 to 2e-7 measured), which the
            # rounding hides unless it straddles an edge: about one 60 s episode in 300.
            # (lb None: the solution is in its box already, clipped by the same min / max)
            du = np.round(raw if lb is None else np.clip(raw, lb, ub), COMMAND_DECIMALS)
            u_seq = u_bar + du.reshape(cfg.n_inputs, NU)
            self._prev = u_seq
            u = u_seq[0]
        elif self._prev is not None:
            u_seq = np.vstack([self._prev[1:], self._prev[-1:]])
            self._prev = u_seq
            u = u_seq[0]
            status = "qp_failed_shifted_previous"
        else:
            u = u_bar.copy()
            status = "qp_failed_hover"
        u = np.clip(u, self.u_lb, self.u_ub)
        data.ctrl[self.act_wrench] = u[:6]
        data.ctrl[self.act_arm] = u[6:]
        self._remember(data, s)
        return {"status": status, **info}

    # ------------------------------------------------------------------ the wrench observer
    @property
    def wrench_estimate(self) -> np.ndarray:
        """The robot's estimate of the external wrench on its base, ``(6,)``: force (N) and
        torque (N m) at the base origin in the body frame, from its own state history alone
        (``observer.py``); never the simulator's applied force."""
        return self.observer.estimate.copy()

    def _remember(self, data, s: np.ndarray) -> None:
        """The observer's next step predicts from this tick's state, the command sent and the
        model locked here."""
        self.observer.remember(s, np.concatenate([data.ctrl[self.act_wrench], data.ctrl[self.act_arm]]),
                               self.dyn.kernel_params())

    def _solve_condensed(self, data, p_ref, R_ref):
        """The tick's QP condensed (``MPCProblem``) and solved by the dense solver: ``(du (n,),
        u_bar, lb, ub, solved)``."""
        prob, _ = self._problem(data, self.control_config, rows=False)
        g = prob.linear_term_at(p_ref, R_ref)[None]
        raw, ok = self._qp.solve_raw(prob.H[None], g, prob.lb[None], prob.ub[None], slots=[0])
        return raw[0], prob.u_bar, prob.lb, prob.ub, bool(ok[0])

    def _tick_command(self, data, ref: Reference, k0: int, m: int) -> int:
        """The tick on its stages and its command, written to ``data.ctrl``, in one call
        (``mpc_kernels.tick_command``) on the reference's 50 Hz grid: its status (``LQR_OK``:
        commanded; the last solution in ``self._u_seq``)."""
        s, u_bar, du = self._tick_buffers  # s: the state control() read
        return mpc_kernels.tick_command(s, self.theta_ref, self.arm.chain, self.dyn.kernel_params(), self._tick_config,
                                        ref.grid_positions, ref.grid_rotations, k0, m, *self._knot_buffers,
                                        self._active, u_bar, du, self._u_seq, data.ctrl, self.act_wrench,
                                        self.act_arm)

    def _solve_stages(self, data, p_ref, R_ref):
        """The tick's QP on its stages (``mpc_kernels.tick``), from the last tick's active set:
        ``(du (n,), u_bar, None, None, True)`` (``du`` within its bounds; both are buffers the
        next call overwrites), or ``solved = None``
        where the Riccati solve did not finish (a stage not positive definite, or the active
        set not settled; the caller then solves the condensed QP, and the next tick starts from
        no active bound)."""
        s, u_bar, du = self._tick_buffers
        self._read_state(data, s)  # (control() has read it: this path is the rare one)
        status = mpc_kernels.tick(s, self.theta_ref, self.arm.chain, self.dyn.kernel_params(), self._tick_config,
                                  np.ascontiguousarray(p_ref), np.ascontiguousarray(R_ref), self._active, u_bar, du)
        if status != LQR_OK:
            self._active[:] = FREE
            return None, None, None, None, None
        return du.reshape(-1), u_bar, None, None, True

    # ------------------------------------------------------------------ L_track
    def tracking_cost_grad(self, model, data, actions: np.ndarray, gradient: str = "exact"
                           ) -> tuple[np.ndarray, np.ndarray]:
        """``L_track`` of env actions ``(B, 16, 10)`` (float64, relative to the measured tcp
        pose) and its exact gradient with respect to them: the cost's MPC (:attr:`cost_config`)
        from the measured state, its QP solved exactly for each action's references at the
        knots, the weighted EE residuals summed; the gradient through the residuals and the
        QP's active-set sensitivity (``gradient="frozen"``: the QP's solution held fixed),
        compiled where it pays (``cost_kernels.cost_residual`` and its pull-back). Returns
        ``(cost (B,), d cost / d actions (B, 16, 10))``; the width column's gradient is zero.
        Its torch twin, autograd through the QP layer, is ``tests/oracles/uam_cost.py``."""
        check_gradient_mode(gradient)
        a, c, sol, r = self._cost_forward(data, actions)
        prob, w = c["prob"], c["w_np"]
        cost = (w * r * r).sum(axis=(1, 2))
        r_bar = 2.0 * w * r
        if gradient == "exact":
            g_bar, _ = sol.vjp(r_bar.reshape(a.shape[0], -1) @ prob.M_ee)
            r_bar = r_bar + (g_bar @ prob.G_ee).reshape(r.shape)
        a_bar = np.empty_like(a)
        cost_kernels.cost_residual_vjp(a, c["idx"], c["T_now_np"][:3, :3], prob.R_ee, np.ascontiguousarray(r_bar),
                                       a_bar)
        return cost, a_bar

    def tracking_cost_knots(self, model, data, actions: np.ndarray) -> np.ndarray:
        """The cost's terms at its knots, ``(B, 16)`` (:meth:`tracking_cost_grad`'s forward
        pass; they add up to its cost)."""
        _, c, _, r = self._cost_forward(data, actions)
        return (c["w_np"] * r * r).sum(axis=2)

    @property
    def knot_weights(self) -> np.ndarray:
        return np.array(MPCProblem.weights(self.cost_config)[0][:6])

    def _cost_forward(self, data, actions: np.ndarray):
        """The cost's forward pass: the actions (float64), the state's cost terms
        (:meth:`_cost_terms`), the QP's solution for each action and the EE residuals at the
        knots ``r (B, N, 6)``."""
        cfg = self.cost_config
        c = self._cost_terms(data)
        idx = c["idx"]
        if idx[-1] >= actions.shape[1]:
            raise ValueError(f"cost horizon {cfg.horizon} x {cfg.dt} s is longer than the action")
        prob, T_now = c["prob"], c["T_now_np"]
        a = np.ascontiguousarray(actions, dtype=np.float64)
        B, N = a.shape[0], cfg.horizon
        r0 = np.empty((B, N, 6))
        cost_kernels.cost_residual(a, idx, T_now[:3, :3], T_now[:3, 3], prob.p_ee, prob.R_ee, c["drift_np"], r0)
        g = prob.g_fixed + r0.reshape(B, -1) @ prob.G_ee.T
        batch = (lambda m: m[None]) if B == 1 else (lambda m: np.broadcast_to(m, (B, *m.shape)))  # views
        if self.cost_qp == "proxsuite":
            if self._cost_proxsuite is None:
                self._cost_proxsuite = ProxsuiteBoxQP(prob.H.shape[0])
            sol = self._cost_proxsuite.solve(batch(prob.H), g, batch(prob.lb), batch(prob.ub))
        else:
            sol = solve_box_qp(batch(prob.H), g, batch(prob.lb), batch(prob.ub), factor=c["factor"])
        r = r0 + (sol.x @ prob.M_ee.T).reshape(B, N, 6) + c["sag"]
        return a, c, sol, r

    def _cost_terms(self, data) -> dict[str, Any]:
        """The cost's MPC problem from the measured state, with its tensors, kept while the
        state (time, positions, velocities, actuator states and the joint reference) is the one
        it was built from: a guided sampling call costs 16 or more candidate actions from one
        state, and the problem (linearisation, condensing, about 1.5 ms) depends on the state
        alone. Any change of the state, or a reset, builds it anew."""
        key = np.concatenate([[data.time], data.qpos, data.qvel, data.act, self.theta_ref, self.observer.estimate])
        c = self._cost_cache
        if c is not None and np.array_equal(c["key"], key):
            return c
        prob, x = self._problem(data, self.cost_config)
        N = self.cost_config.horizon
        # the estimated wrench's push on the closed loop, which the plan (the controller's
        # problem, blind to it) does not see: the EE residual's shift at the knots
        sag = np.zeros((N, 6))
        every = int(round(self.cost_config.dt / CONTROL_DT))
        est = self.observer.estimate
        if np.any(est):
            mpc_kernels.wrench_sag(x.flat()[0], self.arm.chain, self.dyn.kernel_params(), self._tick_config,
                                   self.control_config.horizon, CONTROL_DT, self.dyn.substeps(CONTROL_DT),
                                   est, every, sag)
        self._cost_cache = c = {
            "key": key, "prob": prob,
            "T_now_np": np.ascontiguousarray(self.ee_pose(data)), "drift_np": np.ascontiguousarray(prob.r_ee_drift),
            "w_np": np.ascontiguousarray(prob.w_ee.reshape(N, 6)), "sag": sag,
            # H's Cholesky factor, which every candidate's QP starts from (box_qp.solve_box_qp)
            "factor": cholesky_factor(prob.H),
            # the waypoints the knots read: knot k (k = 1..N) sits at k * dt, waypoint j at (j + 1) * 0.1 s
            "idx": np.array([int(round(k * self.cost_config.dt / POLICY_DT)) - 1 for k in range(1, N + 1)])}
        return c


class UAMDisturbed(UAM):
    name = "UAMDisturbed"

    def __init__(self, force_range: dict | None = None, **kw) -> None:
        super().__init__(**kw)
        self.force_range = dict(DISTURBANCE_RANGE if force_range is None else force_range)

    def build(self, arena: Arena, task_name: str) -> None:
        if task_name not in self.force_range:
            raise ValueError(f"UAMDisturbed has no disturbance force for task {task_name!r} (it has "
                             f"{sorted(self.force_range)}); give one: UAMDisturbed(force_range={{...}})")
        super().build(arena, task_name)

    def reset(self, model, data, T_ee, rng) -> None:
        super().reset(model, data, T_ee, rng)
        self._rng = np.random.default_rng(rng.integers(2 ** 63))
        self._F = self.force_range[self.task_name]
        self._target = self._rng.uniform(-self._F, self._F, 3)
        self._force = np.zeros(3)
        self._next_draw = DISTURBANCE_PERIOD
        self._t = 0.0

    def physics_step(self, model, data, nstep: int) -> None:
        self._disturb(model, data, nstep)
        mujoco.mj_step(model, data, nstep)

    def provenance_config(self) -> dict[str, Any]:
        """The UAM's, with the disturbance's range (per task), period and filter."""
        cfg = super().provenance_config()
        cfg["constants"] = {**cfg["constants"], "DISTURBANCE_RANGE": DISTURBANCE_RANGE,
                            "DISTURBANCE_PERIOD": DISTURBANCE_PERIOD, "DISTURBANCE_ALPHA": DISTURBANCE_ALPHA}
        return cfg

    def _disturb(self, model, data, nstep: int) -> None:
        """The disturbance force on the base for the next ``nstep`` physics steps: the filter
        advances once per 20 ms control tick; its target is redrawn every 0.8 s."""
        self._t += nstep * model.opt.timestep
        if self._t >= self._next_draw - 1e-9:
            self._target = self._rng.uniform(-self._F, self._F, 3)
            self._next_draw += DISTURBANCE_PERIOD
        # the first-order filter toward the target, written to the base's applied force
        model_kernels.disturb(self._force, self._target, DISTURBANCE_ALPHA, data.xfrc_applied, self.base_body)

    @property
    def disturbance(self) -> np.ndarray:
        return self._force.copy()


def _servo_gain(robot: mjcf.RootElement, joint: str, attr: str) -> float:
    act = robot.find("actuator", joint)
    v = getattr(act, attr)
    if v is None:
        v = getattr(act.dclass.position, attr)
    return float(v)
