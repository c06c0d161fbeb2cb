"""The UAM's model, compiled (numba): the RK4 step of the rigid airframe with its arm and
rotors (:func:`rk4`), its finite-difference linearisation (:func:`linearize`), and the state
read from MuJoCo's, the base's finite check and the disturbance's filter. The mathematics is
documented in ``model.py``; this file only executes it, in float64 without fast-math (the
SO(3) helpers are ``umiable_bench.so3``'s)."""
from __future__ import annotations

from collections import namedtuple

import numpy as np
from numba import njit

from umiable_bench.so3 import exp_into, log_into

_OPT = dict(cache=True, nogil=True)
_G = -9.81

# A state is stored flat: p (0:3), R row-major (3:12), v (12:15), w (15:18), theta (18:22),
# wrench (22:28); its error coordinates are dp, dphi (R -> R exp([dphi])), dv, dw, dtheta,
# dwrench (22 numbers).
NS, NXE, NTH = 28, 22, 4

# The model's parameters (``UAMDynamics.kernel_params``): the locked spatial inertia ``Y``
# (6, 6) and its inverse, the total mass, the centre of mass at ``theta0`` and its Jacobian in
# the joint angles, the servos' time constants ``tau`` (4,), the rotors' ``tau_f`` and the
# arm's momentum coupling ``K = Y^-1 M_ba`` (6, 4): the base velocity the arm's joint rates
# take from the airframe (``model.py``).
Dynamics = namedtuple("Dynamics", "Y Yinv mass com com_jac theta0 tau tau_f coupling")


@njit(**_OPT)
def _row_dot6(M, i, v):
    """``sum_j M[i, j] v[j]`` over six columns, summed from zero in column order."""
    acc = 0.0
    for j in range(6):
        acc += M[i, j] * v[j]
    return acc

@njit(**_OPT)
def _derivatives(s, u, dyn, d):
    """``d = (p', w, nu_l', w', theta', f')`` (the rotation's rate is the base's body rate
    ``w``): ``theta' = (theta_cmd - theta) / tau``, the base's velocity ``nu = nu_l - K theta'``,
    ``p' = R v``, ``h' = f + F_gravity(R) - nu x* h`` for the whole UAM's momentum ``h = Y nu_l``
    about the base origin, ``f' = (wrench_cmd - f) / tau_f``; gravity acts at the centre of
    mass ``com + com_jac (theta - theta0)`` (``dyn``: the :data:`Dynamics`)."""
    Y, Yinv, mass, com, com_jac, theta0, tau, tau_f, K = dyn
    nl = s[12:18]
    # h = Y nu_l and, below, Yinv h': loops (a BLAS call per 6x6 product costs more), in
    # scalars (an array here would be a heap allocation per call, and the model is called ~130
    # times a tick)
    n0, n1, n2 = _row_dot6(Y, 0, nl), _row_dot6(Y, 1, nl), _row_dot6(Y, 2, nl)
    t0, t1, t2 = _row_dot6(Y, 3, nl), _row_dot6(Y, 4, nl), _row_dot6(Y, 5, nl)
    for i in range(NTH):
        d[12 + i] = (u[6 + i] - s[18 + i]) / tau[i]
    # the base's own velocity: the locked one less what the arm's joint rates take
    v0, v1, v2, w0, w1, w2 = nl[0], nl[1], nl[2], nl[3], nl[4], nl[5]
    for j in range(NTH):
        r = d[12 + j]
        v0 -= K[0, j] * r
        v1 -= K[1, j] * r
        v2 -= K[2, j] * r
        w0 -= K[3, j] * r
        w1 -= K[4, j] * r
        w2 -= K[5, j] * r
    # weight in the body frame: m R^T g (R[2, i] is s[9 + i]); its moment about the base: com x f
    f0, f1, f2 = mass * s[9] * _G, mass * s[10] * _G, mass * s[11] * _G
    c0, c1, c2 = com[0], com[1], com[2]
    for j in range(NTH):
        dth = s[18 + j] - theta0[j]
        c0 += com_jac[0, j] * dth
        c1 += com_jac[1, j] * dth
        c2 += com_jac[2, j] * dth
    h = (s[22] + f0 - (w1 * n2 - w2 * n1),
         s[23] + f1 - (w2 * n0 - w0 * n2),
         s[24] + f2 - (w0 * n1 - w1 * n0),
         s[25] + (c1 * f2 - c2 * f1) - (v1 * n2 - v2 * n1) - (w1 * t2 - w2 * t1),
         s[26] + (c2 * f0 - c0 * f2) - (v2 * n0 - v0 * n2) - (w2 * t0 - w0 * t2),
         s[27] + (c0 * f1 - c1 * f0) - (v0 * n1 - v1 * n0) - (w0 * t1 - w1 * t0))
    for i in range(6):  # nu_l' = Yinv h': d[6:12]
        a = 0.0
        for j in range(6):
            a += Yinv[i, j] * h[j]
        d[6 + i] = a
    for i in range(3):
        d[i] = s[3 + 3 * i] * v0 + s[4 + 3 * i] * v1 + s[5 + 3 * i] * v2
    d[3], d[4], d[5] = w0, w1, w2
    for i in range(6):
        d[16 + i] = (u[i] - s[22 + i]) / tau_f

@njit(**_OPT)
def locked_inertia(M, Y, com):
    """From the joint-space inertia ``M`` (Pinocchio's CRBA, free-flyer first): the base's
    6x6 block symmetrised, ``Y``, and the centre of mass ``com`` in the body frame from
    ``Y[3:, :3] = m [c]x``; returns the mass ``Y[0, 0]``. The numpy steps it replaced, bit
    for bit (the inverse stays LAPACK's: the model's forward differences turn its last bits
    into 1e-9 of the linearisation, and so into other commands)."""
    for i in range(6):
        for j in range(6):
            Y[i, j] = 0.5 * (M[i, j] + M[j, i])
    mass = Y[0, 0]
    com[0] = Y[5, 1] / mass
    com[1] = Y[3, 2] / mass
    com[2] = Y[4, 0] / mass
    return mass

@njit(**_OPT)
def _advance(s, d, a, out, E):
    """``out = s (+) a d`` with the rotation advanced as ``R exp([a w])`` (``E`` a 3 x 3
    scratch)."""
    exp_into(a * d[3], a * d[4], a * d[5], E)
    for i in range(3):
        out[i] = s[i] + a * d[i]
        for j in range(3):
            out[3 + 3 * i + j] = s[3 + 3 * i] * E[0, j] + s[4 + 3 * i] * E[1, j] + s[5 + 3 * i] * E[2, j]
    for i in range(12, NS):
        out[i] = s[i] + a * d[i - 6]

@njit(**_OPT)
def rk4(s, u, dt, n_sub, dyn, out):
    """``n_sub`` RK4 steps of ``dt / n_sub`` (the rotor and servo lags are stiff for the cost's
    coarse knots); the rotation advances by the exponential of the RK4-weighted body rate,
    each stage's rotation by that stage's rate."""
    k, st, cur, comb, E = _rk4_scratch()
    _rk4(s, u, dt, n_sub, dyn, out, k, st, cur, comb, E)

@njit(**_OPT)
def _rk4_scratch():
    return np.empty((4, NXE)), np.empty(NS), np.empty(NS), np.empty(NXE), np.empty((3, 3))

@njit(**_OPT)
def _rk4(s, u, dt, n_sub, dyn, out, k, st, cur, comb, E):
    """:func:`rk4` on the scratch of :func:`_rk4_scratch` (``cur`` may not be ``s``)."""
    h = dt / n_sub
    cur[:] = s
    for _ in range(n_sub):
        _derivatives(cur, u, dyn, k[0])
        _advance(cur, k[0], 0.5 * h, st, E)
        _derivatives(st, u, dyn, k[1])
        _advance(cur, k[1], 0.5 * h, st, E)
        _derivatives(st, u, dyn, k[2])
        _advance(cur, k[2], h, st, E)
        _derivatives(st, u, dyn, k[3])
        for i in range(NXE):
            comb[i] = (k[0, i] + 2.0 * k[1, i] + 2.0 * k[2, i] + k[3, i]) / 6.0
        _advance(cur, comb, h, out, E)
        cur[:] = out

@njit(**_OPT)
def rk4_batch(S, U, dt, n_sub, dyn, out):
    for k in range(S.shape[0]):
        rk4(S[k], U[k], dt, n_sub, dyn, out[k])

@njit(**_OPT)
def _minus(a, b, out, M, phi):
    """``a (-) b`` in error coordinates ``(dp, log(R_b^T R_a), dv, dw, dtheta, dwrench)``, on a
    3 x 3 and a 3 scratch."""
    for i in range(3):
        for j in range(3):
            M[i, j] = b[3 + i] * a[3 + j] + b[6 + i] * a[6 + j] + b[9 + i] * a[9 + j]
    log_into(M, phi)
    for i in range(3):
        out[i] = a[i] - b[i]
        out[3 + i] = phi[i]
    for i in range(12, NS):
        out[i - 6] = a[i] - b[i]

@njit(**_OPT)
def linearize(s, u, dt, n_sub, eps, dyn, A, B, c, nominal):
    """``A = d x+ / d dx``, ``B = d x+ / d du`` of the RK4 map by forward differences in error
    coordinates, ``c = x+ (-) x`` of the nominal step (written to ``nominal``)."""
    nu = B.shape[1]
    k, st, cur, comb, E = _rk4_scratch()
    M, phi = np.empty((3, 3)), np.empty(3)
    _rk4(s, u, dt, n_sub, dyn, nominal, k, st, cur, comb, E)
    _minus(nominal, s, c, M, phi)
    sp = np.empty(NS)
    up = np.empty(nu)
    out = np.empty(NS)
    col = np.empty(NXE)
    d = np.zeros(NXE)
    for i in range(NXE + nu):
        up[:] = u
        if i < NXE:
            d[:] = 0.0
            d[i] = eps
            _advance(s, d, 1.0, sp, E)  # s (+) eps e_i
        else:
            sp[:] = s
            up[i - NXE] += eps
        _rk4(sp, up, dt, n_sub, dyn, out, k, st, cur, comb, E)
        _minus(out, nominal, col, M, phi)
        for r in range(NXE):
            if i < NXE:
                A[r, i] = col[r] / eps
            else:
                B[r, i - NXE] = col[r] / eps

@njit(**_OPT)
def base_finite(qpos, qvel, qa, da):
    """Whether the base's position, quaternion (``qpos[qa:qa + 7]``) and velocity
    (``qvel[da:da + 6]``) are all finite: ``UAM.control``'s screen, decided as its numpy checks
    decide it."""
    for i in range(7):
        if not np.isfinite(qpos[qa + i]):
            return False
    for i in range(6):
        if not np.isfinite(qvel[da + i]):
            return False
    return True

@njit(**_OPT)
def disturb(force, target, alpha, xfrc, body):
    """``UAMDisturbed._disturb``'s filter step and its write: ``force += alpha (target -
    force)`` as numpy's elementwise operations make it, then ``xfrc[body, :3] = force``."""
    for j in range(3):
        force[j] += alpha * (target[j] - force[j])
        xfrc[body, j] = force[j]

@njit(**_OPT)
def measured_state(qpos, qvel, act, qa, da, arm_qadr, arm_dadr, wrench_actadr, K, s):
    """The flat state ``s (28)`` from MuJoCo's ``qpos``, ``qvel`` and actuator states: base
    position, rotation (from the normalised wxyz quaternion), the locked velocity ``nu + K
    theta'`` (the base's linear velocity turned into the body frame, MuJoCo's free joint having
    it in the world frame; its body rate; the arm's joint rates through the coupling ``K`` of
    the configuration read), arm angles and the rotors' wrench (``UAM.measured_state``)."""
    w, x, y, z = qpos[qa + 3], qpos[qa + 4], qpos[qa + 5], qpos[qa + 6]
    nq = np.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / nq, x / nq, y / nq, z / nq
    R = np.empty((3, 3))
    R[0, 0], R[0, 1], R[0, 2] = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
    R[1, 0], R[1, 1], R[1, 2] = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
    R[2, 0], R[2, 1], R[2, 2] = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
    for i in range(3):
        s[i] = qpos[qa + i]
        for j in range(3):
            s[3 + 3 * i + j] = R[i, j]
        s[12 + i] = R[0, i] * qvel[da] + R[1, i] * qvel[da + 1] + R[2, i] * qvel[da + 2]
        s[15 + i] = qvel[da + 3 + i]
    for j in range(NTH):
        s[18 + j] = qpos[arm_qadr[j]]
        r = qvel[arm_dadr[j]]
        for i in range(6):
            s[12 + i] += K[i, j] * r
    for j in range(6):
        s[22 + j] = act[wrench_actadr[j]]
