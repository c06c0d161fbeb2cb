"""Dynamics of the aerial manipulator for its MPC: Pinocchio's composite rigid body, a
first-order model of the rotors (the wrench follows its command with a lag) and of the
arm's servos, with an RK4 step on SO(3) (compiled: ``model_kernels.py``).

State ``x = (p, R, v, w, theta, f)``: base position (world), base rotation, the *locked*
velocity ``nu_l = (v, w)`` (body frame, Pinocchio's free-flyer convention), arm joint
angles, and the body wrench the rotors produce now. Input ``u = (wrench command (6, body
frame, at the base origin), theta_cmd (4))``.

    theta' = (theta_cmd - theta) / tau_servo,   nu = nu_l - K theta',
    p' = R v_base,   R' = R [w_base]x,   h' = f + F_gravity(R, theta) - nu x* h,   h = Y nu_l,
    f' = (wrench_cmd - f) / tau_rotor

``h`` is the whole UAM's spatial momentum about the base origin in the body frame, ``Y nu +
M_ba theta'`` (the first rows of Pinocchio's ``M qdot``): only external wrenches change it,
so the servos' torques, internal, drop out, and the arm's motion turns the airframe as it
does in the simulation. ``nu_l = h / Y`` is the velocity the base would have with the arm at
rest; the base's own is ``nu = nu_l - K theta'`` with ``K = Y^-1 M_ba``. At the arm's
working pose a 1 rad/s shoulder rate takes 0.63 rad/s of pitch rate from the airframe; a
model without the coupling, replaying an executed step's commands, ends 0.4 rad off the
simulated attitude after 0.8 s (``benchmarks/cost_fidelity.py --model-error``).
A multirotor's wrench comes from rotor speeds, which take tens of milliseconds to change
(motor and propeller inertia against the ESC's torque): the first-order lag is the usual
model of it, and the simulated UAM has the same lag (MuJoCo filter actuators), measured by
the ESCs' speed telemetry. The servos are first order too (stiff, heavily damped position
servos: the arm's own inertia settles in about 3 ms). ``Y`` (6 x 6) and ``M_ba`` (6 x 4)
are Pinocchio's CRBA blocks on the UAM's own MJCF with a free-flyer root, locked at the
current arm configuration. As the arm moves, the centre of mass moves with it, to first
order about the measured angles (``c(theta) = c0 + J_c (theta - theta0)``, Pinocchio's
centre-of-mass Jacobian), so the model predicts the gravity torque an arm motion puts on
the airframe; ``Y`` and ``K`` stay at the measured angles over the horizon. Error coordinates for
linearisation: ``dx = (dp (world), dphi (body), dv, dw, dtheta, df)``, 22 numbers.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from umiable_bench import geometry as geo
from umiable_bench.embodiments.uam import model_kernels as kern

GRAVITY = np.array([0.0, 0.0, -9.81])

MAX_SUBSTEP = 0.04  # s, the longest RK4 step the model takes
NX, NU = 22, 10
LINEARIZE_EPS = 1e-7  # the MPC's forward-difference step (error coordinates and inputs)


@dataclass
class State:
    p: np.ndarray  # (K, 3)
    R: np.ndarray  # (K, 3, 3)
    v: np.ndarray  # (K, 3)
    w: np.ndarray  # (K, 3)
    th: np.ndarray  # (K, 4)
    f: np.ndarray  # (K, 6) the wrench the rotors produce now

    def retract(self, dx: np.ndarray) -> "State":
        """``x (+) dx`` for ``dx (K, 22)``."""
        return State(self.p + dx[:, 0:3], self.R @ geo.so3_exp(dx[:, 3:6]), self.v + dx[:, 6:9],
                     self.w + dx[:, 9:12], self.th + dx[:, 12:16], self.f + dx[:, 16:22])

    def minus(self, other: "State") -> np.ndarray:
        """``self (-) other``: (K, 22)."""
        return np.concatenate([self.p - other.p, geo.so3_log(np.swapaxes(other.R, -1, -2) @ self.R),
                               self.v - other.v, self.w - other.w, self.th - other.th, self.f - other.f], axis=1)

    def repeat(self, K: int) -> "State":
        return State(*(np.repeat(a, K, axis=0) for a in (self.p, self.R, self.v, self.w, self.th, self.f)))

    def flat(self) -> np.ndarray:
        """``(K, 28)``: p, R row-major, v, w, theta, wrench (the compiled kernels' layout)."""
        K = self.p.shape[0]
        return np.ascontiguousarray(np.concatenate(
            [self.p, self.R.reshape(K, 9), self.v, self.w, self.th, self.f], axis=1), dtype=float)

    @staticmethod
    def from_flat(s: np.ndarray) -> "State":
        return State(s[:, 0:3], s[:, 3:12].reshape(-1, 3, 3), s[:, 12:15], s[:, 15:18], s[:, 18:22], s[:, 22:28])


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of ``(K, 3)`` arrays (np.cross's axis handling costs more than
    the arithmetic at these sizes)."""
    a0, a1, a2 = a[:, 0], a[:, 1], a[:, 2]
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=1)


class UAMDynamics:
    """The MPC's model of the UAM (see the module docstring)."""

    def __init__(self, model: pin.Model, arm_idx_q: np.ndarray, servo_tau: np.ndarray,
                 rotor_tau: float) -> None:
        if model.joints[1].shortname() != "JointModelFreeFlyer":
            raise ValueError("the UAM's Pinocchio model needs a free-flyer root joint")
        self.model = model
        self.data = model.createData()
        self.arm_idx_q = np.asarray(arm_idx_q)
        by_q = {model.joints[j].idx_q: model.joints[j].idx_v for j in range(1, model.njoints)}
        self.arm_idx_v = np.array([by_q[int(i)] for i in self.arm_idx_q])
        self.servo_tau = np.asarray(servo_tau, dtype=float)
        if not rotor_tau > 0:
            raise ValueError(f"rotor_tau must be a positive time constant in seconds, got {rotor_tau!r}")
        self.rotor_tau = float(rotor_tau)
        self._neutral = pin.neutral(model)
        v = self.arm_idx_v  # the arm's columns as a slice where they are consecutive (the same values)
        self._arm_v = slice(int(v[0]), int(v[-1]) + 1) if len(v) and np.array_equal(v, np.arange(v[0], v[-1] + 1)) \
            else None
        self.set_configuration(np.zeros(len(arm_idx_q)))

    def set_configuration(self, theta: np.ndarray) -> None:
        """Lock the composite inertia at arm angles ``theta`` (called at every control step);
        the centre of mass follows the arm to first order (Pinocchio's centre-of-mass Jacobian)."""
        q = self._neutral.copy()
        q[self.arm_idx_q] = theta
        M = pin.crba(self.model, self.data, q)
        # the base's block symmetrised, the mass and, from Y[3:, :3] = m [c]x, the centre of
        # mass c in the body frame (one compiled call); the inverse LAPACK's
        self.Y, self.com = np.empty((6, 6)), np.empty(3)
        self.mass = kern.locked_inertia(M, self.Y, self.com)
        self.Y_inv = np.linalg.inv(self.Y)
        # the arm's momentum coupling: K = Y^-1 M_ba, the base's columns against the arm's
        M_ba = M[:6, self._arm_v] if self._arm_v is not None else M[:6, self.arm_idx_v]
        self.coupling = np.ascontiguousarray(self.Y_inv @ M_ba)
        # with the base at the origin, world = body frame: d com / d theta in the body frame
        J = pin.jacobianCenterOfMass(self.model, self.data, q)
        self.com_jac = J[:, self._arm_v].copy() if self._arm_v is not None else np.ascontiguousarray(J[:, self.arm_idx_v])
        self.theta0 = np.array(theta, dtype=float)

    def gravity_wrench(self, R: np.ndarray) -> np.ndarray:
        """Gravity on the whole UAM as a body-frame wrench at the base origin: (K, 6)."""
        f = self.mass * np.einsum("kji,j->ki", R, GRAVITY)
        return np.concatenate([f, cross(np.broadcast_to(self.com, f.shape), f)], axis=1)

    def hover_wrench(self, R: np.ndarray) -> np.ndarray:
        return -self.gravity_wrench(R)

    def kernel_params(self) -> kern.Dynamics:
        """The parameters the compiled model (``model_kernels``) takes, at the current
        configuration."""
        return kern.Dynamics(self.Y, self.Y_inv, self.mass, self.com, self.com_jac, self.theta0, self.servo_tau,
                             self.rotor_tau, self.coupling)

    @staticmethod
    def substeps(dt: float) -> int:
        """RK4 substeps for a step of ``dt``: at most 0.04 s each, so the rotor (0.03 s) and
        servo (0.08 s) lags stay well inside RK4's stability region on the cost's 0.1 s knots."""
        return max(1, int(np.ceil(dt / MAX_SUBSTEP - 1e-9)))

    def step(self, x: State, u: np.ndarray, dt: float) -> State:
        """One RK4 step (``substeps(dt)`` of them) of every state ``(K)``: ``model_kernels.rk4``."""
        S = x.flat()
        out = np.empty_like(S)
        U = np.ascontiguousarray(np.broadcast_to(u, (S.shape[0], NU)), dtype=float)
        kern.rk4_batch(S, U, float(dt), self.substeps(dt), self.kernel_params(), out)
        return State.from_flat(out)

    def linearize(self, x: State, u: np.ndarray, dt: float, eps: float = LINEARIZE_EPS):
        """``dx+ = A dx + B du + c`` about one state and input, by forward differences of the
        RK4 map in error coordinates (``model_kernels.linearize``). This is the controller's
        model, not something differentiated: the tracking-cost gradient is exact for the QP
        built on it."""
        A, B, c = np.empty((NX, NX)), np.empty((NX, NU)), np.empty(NX)
        nominal = np.empty((1, kern.NS))
        kern.linearize(x.flat()[0], np.ascontiguousarray(u[0], dtype=float), float(dt), self.substeps(dt),
                       eps, self.kernel_params(), A, B, c, nominal[0])
        return A, B, c, State.from_flat(nominal)
