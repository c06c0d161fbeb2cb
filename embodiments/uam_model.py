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
from umiable_bench.embodiments import uam_kernels as kern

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

    def _params(self):
        return self.Y, self.Y_inv, self.mass, self.com, self.servo_tau

    def step(self, x: State, u: np.ndarray, dt: float) -> State:
        """One RK4 step of every state ``(K)``; the rotation is advanced by the exponential of
        the RK4-weighted body rate (``uam_kernels.rk4``)."""
        K = x.p.shape[0]
        out = State(np.empty((K, 3)), np.empty((K, 3, 3)), np.empty((K, 3)), np.empty((K, 3)),
                    np.empty(x.th.shape))
        c = np.ascontiguousarray
        kern.rk4_batch(c(x.p, float), c(x.R, float), c(x.v, float), c(x.w, float), c(x.th, float),
                       c(np.broadcast_to(u, (K, NU)), float), float(dt), *self._params(),
                       out.p, out.R, out.v, out.w, out.th)
        return out

    def linearize(self, x: State, u: np.ndarray, dt: float, eps: float = 1e-7):
        """``dx+ = A dx + B du + c`` about one state and input, by forward differences of the
        RK4 map in error coordinates (``uam_kernels.linearize``). This is the controller's
        model, not something differentiated: the tracking-cost gradient is exact for the QP
        built on it."""
        A, B, c = np.empty((NX, NX)), np.empty((NX, NU)), np.empty(NX)
        nom = State(np.empty((1, 3)), np.empty((1, 3, 3)), np.empty((1, 3)), np.empty((1, 3)), np.empty((1, 4)))
        f = lambda a: np.ascontiguousarray(a[0], dtype=float)  # noqa: E731
        kern.linearize(f(x.p), f(x.R), f(x.v), f(x.w), f(x.th), f(u), float(dt), eps, *self._params(),
                       A, B, c, nom.p[0], nom.R[0], nom.v[0], nom.w[0], nom.th[0])
        return A, B, c, nom
