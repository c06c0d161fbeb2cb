"""Dynamics of the aerial manipulator for its MPC: Pinocchio's composite rigid body plus a
first-order model of the arm's servos, vectorised, with an RK4 step on SO(3).

State ``x = (p, R, v, w, theta)``: base position (world), base rotation, base linear and
angular velocity (body frame, Pinocchio's free-flyer convention), arm joint angles.
Input ``u = (wrench (6, body frame, at the base origin), theta_cmd (4))``.

    p' = R v,   R' = R [w]x,   Y nu' = wrench + F_gravity(R) - nu x* (Y nu),
    theta' = (theta_cmd - theta) / tau_servo

``Y`` is the 6x6 spatial inertia of the whole UAM locked at its current arm configuration,
from Pinocchio's CRBA on the UAM's own MJCF with a free-flyer root; the arm's reaction on
the base while it moves is left out of the model (the simulation has it: the MPC treats it
as a disturbance). Error coordinates for linearisation: ``dx = (dp (world), dphi (body),
dv, dw, dtheta)``, 16 numbers.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from umiable_bench import geometry as geo

GRAVITY = np.array([0.0, 0.0, -9.81])
NX, NU = 16, 10


@dataclass
class State:
    p: np.ndarray  # (K, 3)
    R: np.ndarray  # (K, 3, 3)
    v: np.ndarray  # (K, 3)
    w: np.ndarray  # (K, 3)
    th: np.ndarray  # (K, 4)

    def retract(self, dx: np.ndarray) -> "State":
        """``x (+) dx`` for ``dx (K, 16)``."""
        return State(self.p + dx[:, 0:3], self.R @ exp_so3(dx[:, 3:6]), self.v + dx[:, 6:9],
                     self.w + dx[:, 9:12], self.th + dx[:, 12:16])

    def minus(self, other: "State") -> np.ndarray:
        """``self (-) other``: (K, 16)."""
        return np.concatenate([self.p - other.p, geo.so3_log(np.swapaxes(other.R, -1, -2) @ self.R),
                               self.v - other.v, self.w - other.w, self.th - other.th], axis=1)

    def repeat(self, K: int) -> "State":
        return State(*(np.repeat(a, K, axis=0) for a in (self.p, self.R, self.v, self.w, self.th)))


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of ``(K, 3)`` arrays (np.cross's axis handling costs more than
    the arithmetic at these sizes)."""
    a0, a1, a2 = a[:, 0], a[:, 1], a[:, 2]
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=1)


def exp_so3(w: np.ndarray) -> np.ndarray:
    """Rodrigues for ``(K, 3)`` rotation vectors (lean; series near zero)."""
    th2 = np.einsum("ki,ki->k", w, w)
    small = th2 < 1e-12
    th = np.sqrt(np.where(small, 1.0, th2))
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(th) / th)
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(th)) / np.where(small, 1.0, th2))
    K = np.zeros((w.shape[0], 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    return np.eye(3) + a[:, None, None] * K + b[:, None, None] * (K @ K)


def spatial_cross_force(nu: np.ndarray, f: np.ndarray) -> np.ndarray:
    """``nu x* f`` for motions ``(v, w)`` and forces ``(n, tau)``, linear parts first: (K, 6)."""
    v, w, n, tau = nu[:, :3], nu[:, 3:], f[:, :3], f[:, 3:]
    return np.concatenate([cross(w, n), cross(v, n) + cross(w, tau)], axis=1)


class UAMDynamics:
    """The MPC's model of the UAM (see the module docstring)."""

    def __init__(self, model: pin.Model, arm_idx_q: np.ndarray, servo_tau: np.ndarray) -> None:
        if model.joints[1].shortname() != "JointModelFreeFlyer":
            raise ValueError("the UAM's Pinocchio model needs a free-flyer root joint")
        self.model = model
        self.data = model.createData()
        self.arm_idx_q = np.asarray(arm_idx_q)
        self.servo_tau = np.asarray(servo_tau, dtype=float)
        self.set_configuration(np.zeros(len(arm_idx_q)))

    def set_configuration(self, theta: np.ndarray) -> None:
        """Lock the composite inertia at arm angles ``theta`` (called at every control step)."""
        q = pin.neutral(self.model)
        q[self.arm_idx_q] = theta
        M = pin.crba(self.model, self.data, q)
        Y = np.array(M[:6, :6])
        Y = 0.5 * (Y + Y.T)
        self.Y = Y
        self.Y_inv = np.linalg.inv(Y)
        self.mass = float(Y[0, 0])
        # Y[3:, :3] = m [c]x with c the centre of mass in the body frame
        S = Y[3:, :3] / self.mass
        self.com = np.array([S[2, 1], S[0, 2], S[1, 0]])

    def gravity_wrench(self, R: np.ndarray) -> np.ndarray:
        """Gravity on the whole UAM as a body-frame wrench at the base origin: (K, 6)."""
        f = self.mass * np.einsum("kji,j->ki", R, GRAVITY)
        return np.concatenate([f, cross(np.broadcast_to(self.com, f.shape), f)], axis=1)

    def hover_wrench(self, R: np.ndarray) -> np.ndarray:
        return -self.gravity_wrench(R)

    def derivatives(self, x: State, u: np.ndarray):
        nu = np.concatenate([x.v, x.w], axis=1)
        h = u[:, :6] + self.gravity_wrench(x.R) - spatial_cross_force(nu, nu @ self.Y.T)
        acc = h @ self.Y_inv.T
        pdot = np.einsum("kij,kj->ki", x.R, x.v)
        thdot = (u[:, 6:] - x.th) / self.servo_tau
        return pdot, x.w, acc[:, :3], acc[:, 3:], thdot

    def step(self, x: State, u: np.ndarray, dt: float) -> State:
        """One RK4 step; the rotation is advanced by the exponential of the RK4-weighted rate."""
        def shifted(k, a):
            pd, wd, vd, wdd, thd = k
            return State(x.p + a * pd, x.R @ exp_so3(a * wd), x.v + a * vd, x.w + a * wdd, x.th + a * thd)

        k1 = self.derivatives(x, u)
        k2 = self.derivatives(shifted(k1, dt / 2), u)
        k3 = self.derivatives(shifted(k2, dt / 2), u)
        k4 = self.derivatives(shifted(k3, dt), u)
        comb = [(a + 2 * b + 2 * c + d) / 6.0 for a, b, c, d in zip(k1, k2, k3, k4)]
        return State(x.p + dt * comb[0], x.R @ exp_so3(dt * comb[1]), x.v + dt * comb[2],
                     x.w + dt * comb[3], x.th + dt * comb[4])

    def continuous_jacobians(self, x: State, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(A_c (16, 16), B_c (16, 10))``: the model's derivative ``d(dx)/dt`` with respect
        to the error coordinates and the input at one state ``x`` (K = 1) and input ``u``
        (1, 10), in closed form:

            dp'   = R dv - R [v]x dphi            (p' = R v, R -> R exp([dphi]))
            dphi' = dw - [w]x dphi                (R' = R [w]x)
            dnu'  = Y^-1 (dwrench + dF_g - d(nu x* Y nu)),  dF_g = ([f]x; [c]x [f]x) dphi
            dth'  = (dth_cmd - dth) / tau

        with ``f = m R^T g`` the body-frame weight and ``c`` the centre of mass; for a fixed
        force ``F = (n, tau) = Y nu`` the bias derivative is
        ``d(nu x* F)/dnu = crf(nu) Y + [[0, -[n]x], [-[n]x, -[tau]x]]``.
        """
        R, v, w = x.R[0], x.v[0], x.w[0]
        S = geo.skew
        Yi = self.Y_inv
        A = np.zeros((NX, NX))
        A[0:3, 3:6] = -R @ S(v)
        A[0:3, 6:9] = R
        A[3:6, 3:6] = -S(w)
        A[3:6, 9:12] = np.eye(3)
        f = self.mass * (R.T @ GRAVITY)
        dF = np.vstack([S(f), S(self.com) @ S(f)])
        F = self.Y @ np.concatenate([v, w])
        n_, tau = F[:3], F[3:]
        crf = np.zeros((6, 6))
        crf[:3, :3] = crf[3:, 3:] = S(w)
        crf[3:, :3] = S(v)
        dbias = crf @ self.Y
        dbias[:3, 3:] -= S(n_)
        dbias[3:, :3] -= S(n_)
        dbias[3:, 3:] -= S(tau)
        A[6:12, 3:6] = Yi @ dF
        A[6:12, 6:12] = -Yi @ dbias
        A[12:16, 12:16] = -np.diag(1.0 / self.servo_tau)
        B = np.zeros((NX, NU))
        B[6:12, 0:6] = Yi
        B[12:16, 6:10] = np.diag(1.0 / self.servo_tau)
        return A, B

    def linearize(self, x: State, u: np.ndarray, dt: float):
        """``dx+ = A dx + B du + c`` about one state and input: ``c`` is the nonlinear RK4
        step of the nominal (in error coordinates), ``A, B`` the RK4 step of the linearised
        model ``dx' = A_c dx + B_c du`` (:meth:`continuous_jacobians`),

            A = I + hA_c + (hA_c)^2/2 + (hA_c)^3/6 + (hA_c)^4/24,
            B = h (I + hA_c/2 + (hA_c)^2/6 + (hA_c)^3/24) B_c,

        which equal the Jacobians of the nonlinear RK4 map up to the model's curvature over
        one step (a test holds them to finite differences of :meth:`step`). This is the
        controller's model, not something differentiated: the tracking-cost gradient is exact
        for the QP built on it."""
        Ac, Bc = self.continuous_jacobians(x, u)
        hA = dt * Ac
        hA2 = hA @ hA
        hA3 = hA2 @ hA
        I = np.eye(NX)
        A = I + hA + hA2 / 2.0 + hA3 / 6.0 + (hA3 @ hA) / 24.0
        B = dt * ((I + hA / 2.0 + hA2 / 6.0 + hA3 / 24.0) @ Bc)
        nominal = self.step(x, u, dt)
        c = nominal.minus(x)[0]
        return A, B, c, nominal
