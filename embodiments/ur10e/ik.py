"""Velocity-limited differential IK as a box QP, its rollout (paper Eq. 5-6) and the exact
gradient of the rollout's tracking cost.

One IK step from configuration ``q`` (joint velocity ``v``) toward the reference pose
``(p_ref, R_ref)``:

    e   = [p_ref - x(q);  log(R_ref R(q)^T)]                 (world-frame pose error)
    dq* = argmin  0.5 |J dq - e|^2_W + 0.5 lambda |dq|^2 + 0.5 mu |q + dq - q_posture|^2
          s.t.    max(-qd_max dt, v dt - qdd_max dt^2, q_min - q)
                     <= dq <= min(qd_max dt, v dt + qdd_max dt^2, q_max - q)

``lambda`` is the damping that keeps the step well posed at singularities and for unreachable
references (the QP then returns the best feasible step), ``mu`` an optional posture
regulariser. The acceleration bound keeps each commanded step within what the joint motors
can follow, so the plant does what the controller planned. The controller runs it at 50 Hz;
the tracking cost rolls the very same 50 Hz controller over the action's 1.6 s (80 steps on
the reference interpolated exactly as the env interpolates it: linear in position, slerp in
rotation) from the measured configuration and velocity, and sums
``|x(q_t) - p_ref_t|^2 + w_R |e_R(q_t)|^2`` with the paper's ``e_R`` over the 16 waypoints.

The ``exact`` gradient differentiates the whole rollout: the QP's active-set sensitivity at
every step, the Jacobian's own derivative, the SO(3) log's Jacobians, and the joint-limit
bounds that move with ``q`` and the acceleration bounds that move with the previous step
(:meth:`VelocityLimitedIK.rollout_vjp` lists the chain). It is
exact wherever the active sets do not change (the cost is piecewise smooth in the reference;
at a change of active set the one-sided derivatives differ).

The inner loops are compiled with numba in ``ik_kernels.py``: the 50 Hz step, the whole
forward rollout, the whole reverse pass, and (``UR10e.tracking_cost_grad``) the cost with its
gradient through the slerp-sampled reference, without torch (its autograd twin:
``tests/oracles/ur10e_cost.py``). The QPs are solved exactly by
``box_qp`` (the solver the UAM's MPC shares); the kinematics are Pinocchio's, read from its
model into a compiled chain (``PinocchioArm.fk_jacobian_compiled``, held to Pinocchio's own in
the tests). ``solver="proxsuite"`` takes each step's active set from ProxSuite's solution
instead (the rollout step by step): the same exact solution, the library's solver chosen.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from umiable_bench import geometry as geo
from umiable_bench.embodiments import box_qp as qp
from umiable_bench.embodiments.ur10e import cost_kernels
from umiable_bench.embodiments.ur10e import ik_kernels as kern
from umiable_bench.embodiments.kinematics import PinocchioArm
from umiable_bench.embodiments.proxsuite_qp import ProxsuiteBoxQP


@dataclass(frozen=True)
class IKConfig:
    position_weight: float = 1.0
    rotation_weight: float = 0.3  # QP weight on the rotation error (rad vs m)
    damping: float = 1e-4
    posture_weight: float = 0.0
    cost_rotation_weight: float = 0.1  # w_R of the tracking cost


@dataclass
class RolloutTape:
    """What the backward pass needs of a rollout, step-major: ``(T, B, ...)``."""
    H: np.ndarray  # the step's QP Hessian J^T W J + reg I (n, n)
    J: np.ndarray  # the Jacobian at the configuration before step t (6, n)
    e: np.ndarray  # the QP's pose error (6,)
    phi: np.ndarray  # its rotation part, log(R_ref R^T)
    R_ref: np.ndarray
    dq: np.ndarray  # the step
    active: np.ndarray  # the QP's active set in {qp.LOWER, qp.FREE, qp.UPPER}
    kind_lo: np.ndarray  # which lower bound is in force: kern.BOUND_SPEED, _JOINT or _ACCEL
    kind_hi: np.ndarray
    J_next: np.ndarray  # J(q_{t+1})
    R_next: np.ndarray  # R(q_{t+1})
    ok: np.ndarray  # (T, B) the KKT conditions hold

    @property
    def active_fraction(self) -> float:
        return float(np.mean(self.active != qp.FREE))

    @property
    def limit_lo(self) -> np.ndarray:
        """The lower bound in force is the joint limit."""
        return self.kind_lo == kern.BOUND_JOINT

    @property
    def limit_hi(self) -> np.ndarray:
        return self.kind_hi == kern.BOUND_JOINT

    @property
    def accel_bound_active(self) -> np.ndarray:
        """The step sits on an acceleration bound."""
        return (((self.active == qp.LOWER) & (self.kind_lo == kern.BOUND_ACCEL))
                | ((self.active == qp.UPPER) & (self.kind_hi == kern.BOUND_ACCEL)))


class VelocityLimitedIK:
    """The IK-QP of one arm: a 50 Hz control step and the batched tracking-cost rollout."""

    def __init__(self, arm: PinocchioArm, qd_max: np.ndarray, qdd_max: np.ndarray | None = None,
                 config: IKConfig | None = None, q_posture: np.ndarray | None = None) -> None:
        self.arm = arm
        self.qd_max = np.asarray(qd_max, dtype=float)
        if self.qd_max.shape != (arm.n,) or np.any(self.qd_max <= 0):
            raise ValueError(f"qd_max must be {arm.n} positive joint speeds, got {qd_max!r}")
        self.qdd_max = np.full(arm.n, np.inf) if qdd_max is None else np.asarray(qdd_max, dtype=float)
        if self.qdd_max.shape != (arm.n,) or np.any(~(self.qdd_max > 0)):
            raise ValueError(f"qdd_max must be {arm.n} positive joint accelerations, got {qdd_max!r}")
        self.config = config or IKConfig()
        c = self.config
        self.W = np.array([c.position_weight] * 3 + [c.rotation_weight] * 3)
        self.q_posture = np.zeros(arm.n) if q_posture is None else np.asarray(q_posture, dtype=float)
        self.reset()

    def reset(self) -> None:
        """Forget the solvers' warm starts (a new episode must not depend on the last one)."""
        self._proxsuite = ProxsuiteBoxQP(self.arm.n)
        self._active: np.ndarray | None = None  # the last control step's active set

    # ------------------------------------------------------------------ one step
    def qp_terms(self, q, dq_prev, x, R, J, p_ref, R_ref, dt):
        """Batched QP data of one step ``(H, g, lo, hi)`` and the error pieces the backward
        pass needs ``(e, phi, kind_lo, kind_hi)``; ``dq_prev = v dt`` is the joint motion of
        the last step (``None``: no acceleration bound)."""
        B, n = q.shape
        H = np.empty((B, n, n))
        g, lo, hi = np.empty((B, n)), np.empty((B, n)), np.empty((B, n))
        e, phi = np.empty((B, 6)), np.empty((B, 3))
        kind_lo, kind_hi = np.empty((B, n), dtype=np.int8), np.empty((B, n), dtype=np.int8)
        ik = self.kernel_args(dt)[1]
        if dq_prev is None:
            dq_prev, ik = np.zeros((B, n)), ik._replace(acc=np.full(n, np.inf))
        kern.qp_terms(np.ascontiguousarray(q, dtype=float), np.ascontiguousarray(dq_prev, dtype=float), x, R, J,
                      np.ascontiguousarray(p_ref, dtype=float), np.ascontiguousarray(R_ref, dtype=float), ik,
                      H, g, lo, hi, e, phi, kind_lo, kind_hi)
        return H, g, lo, hi, e, phi, kind_lo, kind_hi

    def _proxsuite_guess(self, H, g, lo, hi, slots):
        """ProxSuite's solutions, whether it solved them (to finite values) and their active
        sets, the exact solver's starting guess."""
        raw, ok = self._proxsuite.solve_raw(H, g, lo, hi, slots=slots)
        return raw, ok & np.all(np.isfinite(raw), axis=1), self._proxsuite.active_set(raw, lo, hi)

    def control_step(self, q: np.ndarray, v: np.ndarray, p_ref: np.ndarray, R_ref: np.ndarray, dt: float,
                     warm_start: str = "proxsuite"):
        """One 50 Hz step from configuration ``q`` and joint velocity ``v``. Returns
        ``(dq, status)``; on a solver failure ``dq = 0`` (hold; the plant's motors then brake
        within their own limits) and the status says so. Non-finite input is a
        ``ValueError``: it never reaches the solver.

        The step is the QP's exact solution (:func:`box_qp.solve_box_qp`), found from an
        active-set guess: ``warm_start="proxsuite"`` takes ProxSuite's (warm-started) solution's,
        ``"active_set"`` the previous step's active set, and ProxSuite only where the exact
        solver does not settle from it. The solution is computed on its final active set alone,
        so both give the same step bit for bit wherever they end on the same active set (the
        QP is strictly convex: its active set is unique unless a bound holds with a zero
        multiplier); ``active_set`` skips ProxSuite's solve."""
        if not np.isfinite(q.sum() + v.sum() + p_ref.sum() + R_ref.sum()):  # a screen: finite sums pass
            for name, a in (("q", q), ("v", v), ("p_ref", p_ref), ("R_ref", R_ref)):
                if not np.all(np.isfinite(a)):
                    raise ValueError(f"IK control step got a non-finite {name}: {np.asarray(a).tolist()}")
        if warm_start not in ("proxsuite", "active_set"):
            raise ValueError(f"warm_start must be 'proxsuite' or 'active_set', got {warm_start!r}")
        if warm_start == "active_set":  # the step from the last step's active set, in one compiled call
            n = self.arm.n
            H, g, lo, hi, e, dq = (np.empty((1, n, n)), np.empty((1, n)), np.empty((1, n)), np.empty((1, n)),
                                   np.empty((1, 6)), np.empty((1, n)))
            active = np.zeros((1, n), np.int64) if self._active is None else np.array(self._active, dtype=np.int64)
            if kern.control_qp(np.ascontiguousarray(q, dtype=float)[None], np.asarray(v, dtype=float)[None] * dt,
                               np.ascontiguousarray(p_ref, dtype=float)[None],
                               np.ascontiguousarray(R_ref, dtype=float)[None], *self.kernel_args(dt), active,
                               self._active is not None, H, g, lo, hi, e, dq):
                self._active = active
                return self._step_status(dq[0], lo, hi)
        else:
            x, R, J = self._fk_jacobian(q[None])
            H, g, lo, hi, e, *_ = self.qp_terms(q[None], np.asarray(v, dtype=float)[None] * dt, x, R, J,
                                                p_ref[None], R_ref[None], dt)
        raw, ok, guess = self._proxsuite_guess(H, g, lo, hi, slots=[0])
        if not ok[0]:
            return np.zeros(self.arm.n), {"status": "qp_failed_hold", "error": float(np.linalg.norm(e[0, :3]))}
        # polish ProxSuite's active set: the exact step, independent of the warm start
        sol = qp.solve_box_qp(H, g, lo, hi, guess)
        self._active = sol.active if sol.status_ok[0] else None
        return self._step_status(sol.x[0] if sol.status_ok[0] else np.clip(raw[0], lo[0], hi[0]), lo, hi)

    @staticmethod
    def _step_status(dq: np.ndarray, lo: np.ndarray, hi: np.ndarray):
        saturated = int(np.sum((dq <= lo[0] + 1e-9) | (dq >= hi[0] - 1e-9)))
        return dq, {"status": "ok", "saturated_joints": saturated}

    def solve_pose(self, q_seed: np.ndarray, p_ref: np.ndarray, R_ref: np.ndarray,
                   iters: int = 300, tol: float = 1e-10) -> tuple[np.ndarray, float]:
        """Position IK for resets: iterate the QP without the speed limit (joint limits kept)
        from ``q_seed``. Returns the configuration and the final position error (m)."""
        q = np.array(q_seed, dtype=float)[None]
        err = np.inf
        for _ in range(iters):
            x, R, J = self.arm.fk_jacobian(q)
            H, g, lo, hi, e, *_ = self.qp_terms(q, None, x, R, J, p_ref[None], R_ref[None], dt=1e3)
            err = float(np.linalg.norm(e[0]))
            if err < tol:
                break
            q = q + qp.solve_box_qp(H, g, lo, hi).x
        return q[0], err

    # ------------------------------------------------------------------ rollout
    def rollout(self, q0: np.ndarray, v0: np.ndarray, p_ref: np.ndarray, R_ref: np.ndarray, dt: float,
                solver: str = "active_set"):
        """Roll the IK-QP over ``T`` control steps of ``dt`` from configuration ``q0 (B, n)``
        and joint velocity ``v0 (B, n)``: predicted tcp positions ``(B, T, 3)`` and rotations
        ``(B, T, 3, 3)`` after each step, and the tape for :meth:`rollout_vjp`.
        ``solver``: ``active_set`` starts each step's exact solve from the previous step's
        active set, ``proxsuite`` from ProxSuite's solution (one warm-started solver per step
        and batch row); both return the same exact solution."""
        qp.check_solver(solver)
        B, T = p_ref.shape[:2]
        n = self.arm.n
        if solver == "active_set":
            return self._rollout_compiled(q0, v0, p_ref, R_ref, dt)
        tape = self._tape(T, B, n, R_ref)
        p_ref_t = np.ascontiguousarray(np.swapaxes(p_ref, 0, 1))
        q = np.array(q0, dtype=float)
        dq_prev = np.broadcast_to(np.asarray(v0, dtype=float), q.shape) * dt
        x, R, J = self._fk_jacobian(q)
        xs = np.empty((B, T, 3))
        guess = None
        for t in range(T):
            H, g, lo, hi, e, phi, kind_lo, kind_hi = self.qp_terms(q, dq_prev, x, R, J, p_ref_t[t],
                                                                   tape.R_ref[t], dt)
            if solver == "proxsuite":
                guess = self._proxsuite_guess(H, g, lo, hi, slots=range(1 + t * B, 1 + (t + 1) * B))[2]
            sol = qp.solve_box_qp(H, g, lo, hi, guess)
            dq, guess = sol.x, sol.active
            tape.H[t], tape.J[t], tape.e[t], tape.phi[t], tape.dq[t] = H, J, e, phi, dq
            tape.active[t], tape.kind_lo[t], tape.kind_hi[t], tape.ok[t] = guess, kind_lo, kind_hi, sol.status_ok
            q = q + dq
            dq_prev = dq
            x, R, J = self._fk_jacobian(q)
            xs[:, t] = x
            tape.J_next[t], tape.R_next[t] = J, R
        return xs, np.ascontiguousarray(np.swapaxes(tape.R_next, 0, 1)), tape

    def kernel_args(self, dt: float) -> tuple[kern.Chain, kern.IKParams]:
        """What the compiled step and rollout (``ik_kernels``) take after their own inputs: the
        chain's kinematics (``kinematics_kernels.Chain``) and the QP's weights, damping, posture
        term and the boxes' speed and acceleration steps for control period ``dt`` and joint
        limits (``ik_kernels.IKParams``)."""
        c = self.config
        return self.arm.chain, kern.IKParams(self.W, c.damping + c.posture_weight, c.posture_weight, self.q_posture,
                                             self.qd_max * dt, self.qdd_max * dt * dt, self.arm.lower, self.arm.upper)

    def _fk_jacobian(self, q: np.ndarray):
        return self.arm.fk_jacobian_compiled(q)

    @staticmethod
    def _tape(T: int, B: int, n: int, R_ref: np.ndarray) -> RolloutTape:
        return RolloutTape(H=np.empty((T, B, n, n)), J=np.empty((T, B, 6, n)), e=np.empty((T, B, 6)),
                           phi=np.empty((T, B, 3)), R_ref=np.ascontiguousarray(np.swapaxes(R_ref, 0, 1)),
                           dq=np.empty((T, B, n)), active=np.empty((T, B, n), dtype=np.int64),
                           kind_lo=np.empty((T, B, n), dtype=np.int8), kind_hi=np.empty((T, B, n), dtype=np.int8),
                           J_next=np.empty((T, B, 6, n)), R_next=np.empty((T, B, 3, 3)), ok=np.empty((T, B), dtype=bool))

    def _rollout_compiled(self, q0, v0, p_ref, R_ref, dt):
        """:meth:`rollout` (``active_set``) in one compiled call, ``ik_kernels.rollout``."""
        B, T = p_ref.shape[:2]
        n = self.arm.n
        tape = self._tape(T, B, n, np.asarray(R_ref, dtype=float))
        q = np.ascontiguousarray(np.broadcast_to(np.asarray(q0, dtype=float), (B, n)))
        dq_prev = np.ascontiguousarray(np.broadcast_to(np.asarray(v0, dtype=float), (B, n)) * dt)
        xs = np.empty((B, T, 3))
        kern.rollout(q, dq_prev, np.ascontiguousarray(np.swapaxes(p_ref, 0, 1), dtype=float), tape.R_ref,
                     *self.kernel_args(dt), tape.H, tape.J, tape.e, tape.phi, tape.dq, tape.active, tape.kind_lo,
                     tape.kind_hi, tape.J_next, tape.R_next, tape.ok, xs)
        return xs, np.ascontiguousarray(np.swapaxes(tape.R_next, 0, 1)), tape

    def rollout_vjp(self, tape: RolloutTape, x_bar: np.ndarray, R_bar: np.ndarray):
        """Cotangents of the references ``(p_ref_bar (B,T,3), R_ref_bar (B,T,3,3))`` from those
        of the predicted positions and rotations ``(x_bar (B,T,3), R_bar (B,T,3,3))``.

        Backwards over the steps, with ``q_bar`` the cotangent of ``q_{t+1}``:

        * the cost's pull through ``x(q_{t+1})`` and ``R(q_{t+1})``: ``J^T (x_bar, a)`` with
          ``a = vee(M - M^T)``, ``M = R_bar R^T`` (the Frobenius pairing with a skew matrix);
        * ``q_{t+1} = q_t + dq*``: the QP's active-set sensitivity gives ``g_bar = -y``,
          ``y = H_FF^-1 q_bar_F``, and the cotangent of each active bound;
        * ``H = J^T W J`` and ``g = -J^T W e`` depend on ``q_t`` through ``J``: the Jacobian's
          derivative contracted in closed form (``d(J v)/dq`` from J's own columns);
        * bounds that are joint limits move with ``q_t``; acceleration bounds
          (``dq_{t-1} +- qdd_max dt^2``) pass their cotangent to the previous step's ``dq``,
          which adds to that step's solution cotangent;
        * ``e = (p_ref - x(q_t), log(R_ref R(q_t)^T))``: ``e_bar = W J y``, which goes to
          ``p_ref`` directly and to ``R_ref`` and ``q_t`` through the SO(3) log's Jacobians
          (``J_l^-1(phi)`` and its transpose).
        """
        T, B, n = tape.dq.shape
        p_bar = np.zeros((B, T, 3))
        Rr_bar = np.zeros((B, T, 3, 3))
        c = self.config
        cost_kernels.rollout_vjp(self.W, c.posture_weight, tape.H, tape.J, tape.dq, tape.e,
                         tape.phi, tape.R_ref, tape.active, tape.kind_lo, tape.kind_hi, tape.J_next,
                         tape.R_next, np.ascontiguousarray(x_bar, dtype=float),
                         np.ascontiguousarray(R_bar, dtype=float), p_bar, Rr_bar)
        return p_bar, Rr_bar
