"""EE-centric whole-body MPC of the aerial manipulator (paper Eq. 7-11), one QP per solve.

Real-time iteration, condensed: at each solve the RK4 model is linearised about the measured
state and the hover input (``dx+ = A dx + B du + c``), the stage residuals are linearised
about the measured state (Gauss-Newton), the predicted state errors are eliminated
(``dx = S du + s``) and what is left is a box-constrained QP in the input deviations

    minimise   sum_k |r_ee,k|^2_Q + |v_k|^2_Qv + |theta_k - theta_ref|^2_Qth + |u_k - u_ref|^2_Qu
    subject to u_lb <= u_k <= u_ub

with ``r_ee = (e_p, e_R)``, ``e_R = 1/2 vee(R_ref^T R - R^T R_ref)``. Input bounds are the
actuator limits (wrench) and the joint ranges (joint commands); with the first-order servo
model ``theta_k`` is a convex combination of past commands, so those bounds are also the
state bounds on ``theta``. ``u_ref`` is the hover wrench (not the paper's zero wrench, which
would bias the hover by ``g / Q_u``) and the current joint angles.

The reference enters only the QP's linear term ``g`` (through the stage residuals at the
linearisation point), so ``L_track`` and its exact gradient need only the box QP's
sensitivity with respect to ``g``: :class:`MPCProblem` exposes the ref-independent matrices,
and the torch side builds ``g`` from the references. The 50 Hz tick solves the same QP on
the horizon's stages instead, without condensing (``mpc_kernels.tick``, ``lqr_kernels``);
this condensed form is its fallback, the tracking cost's problem and the tests' reference.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from umiable_bench import geometry as geo
from umiable_bench.embodiments.uam import mpc_kernels as kern
from umiable_bench.embodiments.kinematics import PinocchioArm
from umiable_bench.embodiments.uam.model import LINEARIZE_EPS, NU, NX, State, UAMDynamics

NR = 18  # residual rows per knot: EE pose 6, body velocity 6, joint angles 4, tilt 2


@dataclass(frozen=True)
class MPCConfig:
    horizon: int = 16
    dt: float = 0.04
    q_pos: float = 48.0  # anchor: Q_pos 48
    q_rot: float = 32.0  # anchor: Q_rot 32
    q_vel: float = 1.0
    q_ang_vel: float = 0.5
    q_theta: float = 0.2
    q_wrench: float = 2e-4
    q_torque: float = 2e-3
    q_theta_cmd: float = 0.05
    q_tilt: float = 5.0  # keeps the airframe near level: the EE cost alone is indifferent to it
    input_block: int = 1  # each input is held for this many knots (move blocking)

    def __post_init__(self) -> None:
        for name in ("horizon", "input_block"):
            if not isinstance(getattr(self, name), (int, np.integer)):
                raise ValueError(f"MPC {name} must be an integer, got {getattr(self, name)!r}")
        if self.horizon < 1 or self.input_block < 1 or self.horizon % self.input_block:
            raise ValueError(f"MPC horizon {self.horizon} must be a positive multiple of the input "
                             f"block {self.input_block}")
        if not self.dt > 0:
            raise ValueError(f"MPC knot spacing dt must be positive, got {self.dt!r}")

    @property
    def n_inputs(self) -> int:
        """Input blocks in the horizon: the QP has ``n_inputs * 10`` variables."""
        return self.horizon // self.input_block


class MPCProblem:
    """The condensed QP of one solve, from the measured state; ref-independent parts."""

    def __init__(self, dyn: UAMDynamics, arm: PinocchioArm, x: State, config: MPCConfig,
                 theta_ref: np.ndarray, u_lb: np.ndarray, u_ub: np.ndarray, rows: bool = True) -> None:
        N, dt = config.horizon, config.dt
        self.N, self.dt, self.config = N, dt, config
        self.n_inputs = config.n_inputs
        self._M = self._M_ee = self._G_ee = None
        self._build(dyn, arm, x, theta_ref, u_lb, u_ub, rows or config.input_block != 1)

    _WEIGHTS: dict[MPCConfig, tuple[np.ndarray, np.ndarray]] = {}

    @classmethod
    def weights(cls, config: MPCConfig) -> tuple[np.ndarray, np.ndarray]:
        """The residual rows' weights (18) and the inputs' (10), kept per configuration (read
        only: they are shared)."""
        w = cls._WEIGHTS.get(config)
        if w is None:
            c = config
            w = (np.array([c.q_pos] * 3 + [c.q_rot] * 3 + [c.q_vel] * 3 + [c.q_ang_vel] * 3 + [c.q_theta] * 4
                          + [c.q_tilt] * 2),
                 np.array([c.q_wrench] * 3 + [c.q_torque] * 3 + [c.q_theta_cmd] * 4))
            for a in w:
                a.flags.writeable = False
            cls._WEIGHTS[config] = w
        return w

    def _build(self, dyn, arm, x, theta_ref, u_lb, u_ub, rows: bool) -> None:
        """The construction in one compiled call (``mpc_kernels.problem``; its numpy twin is
        ``tests/oracles/mpc_problem.py``).
        ``rows`` False (one knot per input only, as the 50 Hz controller's): the stacked
        residual matrix is not built, and :meth:`linear_term_at` works from ``G``."""
        N, nb = self.N, self.n_inputs
        n = nb * NU
        w_row, w_u = self.weights(self.config)
        a, R_a, J_a = arm.fk_jacobian(x.th)
        self.u_bar, self.H, self._G = np.empty(NU), np.empty((n, n)), np.empty((N, NR, NU))
        M = np.empty((N, NR, n)) if rows else np.empty((0, NR, n))
        self.g_fixed, self.r_ee_drift = np.empty(n), np.empty((N, 6))
        self.p_ee, self.R_ee, self.lb, self.ub = np.empty(3), np.empty((3, 3)), np.empty(n), np.empty(n)
        kern.problem(x.flat()[0], np.ascontiguousarray(theta_ref, dtype=float), a[0], R_a[0], J_a[0], float(self.dt),
                     dyn.substeps(self.dt), LINEARIZE_EPS, dyn.kernel_params(), w_row, w_u, N, self.config.input_block,
                     np.asarray(u_lb, dtype=float), np.asarray(u_ub, dtype=float), self.u_bar, self.H, self._G, M,
                     self.g_fixed, self.r_ee_drift, self.p_ee,
                     self.R_ee, self.lb, self.ub)
        self._M, self._w_row = M, w_row
        self.w_ee = np.tile(w_row[:6], N)

    @property
    def M_ee(self) -> np.ndarray:
        """``(6N, n)``: the EE residuals per input change."""
        if self._M_ee is None:
            if self._M is None or self._M.shape[0] == 0:
                raise ValueError("this problem was built without its residual rows (rows=False)")
            self._M_ee = self._M[:, :6].reshape(6 * self.N, self.n)
        return self._M_ee

    @property
    def G_ee(self) -> np.ndarray:
        """``(n, 6N)``: ``g = g_fixed + G_ee @ r_ee0(ref)``."""
        if self._G_ee is None:
            self._G_ee = (self.w_ee[:, None] * self.M_ee).T
        return self._G_ee

    def linear_term_at(self, p_ref: np.ndarray, R_ref: np.ndarray) -> np.ndarray:
        """The QP's linear term ``(n,)`` for one reference ``p_ref (N, 3)``, ``R_ref (N, 3, 3)``:
        ``linear_term(reference_residuals(...))[0]`` in one compiled call."""
        g = np.empty(self.n)
        kern.linear_term(self.g_fixed, self._G, self._M, self._w_row, self.p_ee, self.R_ee, self.r_ee_drift,
                         np.ascontiguousarray(p_ref, dtype=float), np.ascontiguousarray(R_ref, dtype=float), g)
        return g

    @property
    def n(self) -> int:
        return self.n_inputs * NU

    def reference_residuals(self, p_ref: np.ndarray, R_ref: np.ndarray) -> np.ndarray:
        """``r_ee0`` (B, N, 6): residuals at the linearisation point plus the drift."""
        e_p = self.p_ee[None, None] - p_ref
        e_R = geo.rotation_error(np.broadcast_to(self.R_ee, R_ref.shape), R_ref)
        return np.concatenate([e_p, e_R], axis=-1) + self.r_ee_drift[None]

    def linear_term(self, r_ee0: np.ndarray) -> np.ndarray:
        return self.g_fixed[None] + r_ee0.reshape(r_ee0.shape[0], -1) @ self.G_ee.T
