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
and the torch side builds ``g`` from the references.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from umiable_bench import geometry as geo
from umiable_bench.embodiments import uam_kernels as kern
from umiable_bench.embodiments.kinematics import PinocchioArm
from umiable_bench.embodiments.uam_model import NU, NX, State, UAMDynamics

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
                 theta_ref: np.ndarray, u_lb: np.ndarray, u_ub: np.ndarray) -> None:
        N, dt = config.horizon, config.dt
        self.N, self.dt, self.config = N, dt, config
        R = x.R[0]
        u_bar = np.concatenate([dyn.hover_wrench(x.R)[0], x.th[0]])
        self.u_bar = u_bar
        A, B, c, _ = dyn.linearize(x, u_bar[None], dt)
        # residual rows per knot, linear in the knot's state error: EE pose (Gauss-Newton,
        # e_R's Jacobian ~ identity), body velocity, joint angles, airframe tilt
        a, R_a, J_a = arm.fk_jacobian(x.th)
        a, R_a, J_a = a[0], R_a[0], J_a[0]
        C = np.zeros((NR, NX))
        C[:3, 0:3] = np.eye(3)
        C[:3, 3:6] = -R @ geo.skew(a)
        C[:3, 12:16] = R @ J_a[:3]
        C[3:6, 3:6] = R_a.T
        C[3:6, 12:16] = R_a.T @ J_a[3:]
        C[6:16, 6:16] = np.eye(10)
        # tilt: x, y of the world's up axis in the body frame; R -> R exp([dphi]) moves it by
        # z_b x dphi
        z_b = R[2]
        C[16:18, 3:6] = geo.skew(z_b)[:2]
        cfg = config
        w_row = np.array([cfg.q_pos] * 3 + [cfg.q_rot] * 3 + [cfg.q_vel] * 3 + [cfg.q_ang_vel] * 3
                         + [cfg.q_theta] * 4 + [cfg.q_tilt] * 2)
        # condensed prediction dx_k = S_k du + s_k and residuals M_k du + C s_k + r_const
        nb = config.n_inputs
        self.n_inputs = nb
        n = nb * NU
        AB, s = np.empty((N, NX, NU)), np.empty((N, NX))
        G, M = np.empty((N, NR, NU)), np.empty((N, NR, n))
        H = np.empty((n, n))
        kern.condense(A, B, c, C, w_row, N, config.input_block, AB, s, G, M, H)
        self.p_ee = x.p[0] + R @ a
        self.R_ee = R @ R_a
        self.M_ee = M[:, :6].reshape(6 * N, n)  # ee residual per input change
        r_off = s @ C.T  # (N, 18): the residuals' drift
        self.r_ee_drift = r_off[:, :6]
        r_off[:, 6:12] += np.concatenate([x.v[0], x.w[0]])
        r_off[:, 12:16] += x.th[0] - theta_ref
        r_off[:, 16:18] += z_b[:2]
        self.w_ee = np.tile(w_row[:6], N)
        w_u = np.tile([cfg.q_wrench] * 3 + [cfg.q_torque] * 3 + [cfg.q_theta_cmd] * 4, nb)
        H[np.diag_indices_from(H)] += w_u
        self.H = 0.5 * (H + H.T)
        M_rest = M[:, 6:].reshape(-1, n)
        self.g_fixed = M_rest.T @ (np.tile(w_row[6:], N) * r_off[:, 6:].reshape(-1))
        self.G_ee = (self.w_ee[:, None] * self.M_ee).T  # g = g_fixed + G_ee @ r_ee0(ref)
        self.lb = np.tile(u_lb - u_bar, nb)
        self.ub = np.tile(u_ub - u_bar, nb)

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
