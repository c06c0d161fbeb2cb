"""Compiled inner loops of the UAM's MPC (numba): the RK4 step of the model, its
finite-difference linearisation, and the condensing of the linearised horizon.

At 50 Hz the MPC linearises the model and condenses a 16-knot horizon at every tick; as
numpy, those were some hundreds of operations on arrays of a few dozen numbers, and their
interpreter overhead (about 1.5 ms a tick) kept the UAM's simulation below 10x real time.
The mathematics is documented in ``uam_model.py`` (the model) and ``mpc.py`` (the QP); this
file only executes it, in float64 without fast-math.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from umiable_bench.embodiments.ik_kernels import so3_log

_OPT = dict(cache=True, nogil=True)
_G = -9.81


@njit(**_OPT)
def _exp(w0, w1, w2, out):
    """Rodrigues' formula (series near zero)."""
    th2 = w0 * w0 + w1 * w1 + w2 * w2
    if th2 < 1e-12:
        a, b = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0
    else:
        th = np.sqrt(th2)
        a, b = np.sin(th) / th, (1.0 - np.cos(th)) / th2
    out[0, 0] = 1.0 - b * (w1 * w1 + w2 * w2)
    out[1, 1] = 1.0 - b * (w0 * w0 + w2 * w2)
    out[2, 2] = 1.0 - b * (w0 * w0 + w1 * w1)
    out[0, 1] = -a * w2 + b * w0 * w1
    out[1, 0] = a * w2 + b * w0 * w1
    out[0, 2] = a * w1 + b * w0 * w2
    out[2, 0] = -a * w1 + b * w0 * w2
    out[1, 2] = -a * w0 + b * w1 * w2
    out[2, 1] = a * w0 + b * w1 * w2


@njit(**_OPT)
def _mat3(A, B, out):
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]


@njit(**_OPT)
def _derivatives(R, v, w, th, u, Y, Yinv, mass, com, tau, pd, vd, wd, thd):
    """``p' = R v``, ``Y nu' = wrench + F_gravity(R) - nu x* (Y nu)``,
    ``theta' = (theta_cmd - theta) / tau`` (``R' = R [w]x`` is handled by the caller)."""
    nu = np.empty(6)
    nu[:3], nu[3:] = v, w
    F = Y @ nu
    n0, n1, n2, t0, t1, t2 = F[0], F[1], F[2], F[3], F[4], F[5]
    h = np.empty(6)
    # weight in the body frame: f = m R^T g; its moment about the base origin: com x f
    f0, f1, f2 = mass * R[2, 0] * _G, mass * R[2, 1] * _G, mass * R[2, 2] * _G
    c0, c1, c2 = com[0], com[1], com[2]
    h[0] = u[0] + f0 - (w[1] * n2 - w[2] * n1)
    h[1] = u[1] + f1 - (w[2] * n0 - w[0] * n2)
    h[2] = u[2] + f2 - (w[0] * n1 - w[1] * n0)
    h[3] = u[3] + (c1 * f2 - c2 * f1) - (v[1] * n2 - v[2] * n1) - (w[1] * t2 - w[2] * t1)
    h[4] = u[4] + (c2 * f0 - c0 * f2) - (v[2] * n0 - v[0] * n2) - (w[2] * t0 - w[0] * t2)
    h[5] = u[5] + (c0 * f1 - c1 * f0) - (v[0] * n1 - v[1] * n0) - (w[0] * t1 - w[1] * t0)
    acc = Yinv @ h
    for i in range(3):
        pd[i] = R[i, 0] * v[0] + R[i, 1] * v[1] + R[i, 2] * v[2]
        vd[i] = acc[i]
        wd[i] = acc[3 + i]
    for i in range(th.shape[0]):
        thd[i] = (u[6 + i] - th[i]) / tau[i]


@njit(**_OPT)
def rk4(p, R, v, w, th, u, dt, Y, Yinv, mass, com, tau, p1, R1, v1, w1, th1):
    """One RK4 step of one state; the rotation advances by the exponential of the
    RK4-weighted body rate, each stage's rotation by that stage's rate."""
    nth = th.shape[0]
    kp = np.empty((4, 3))
    kw = np.empty((4, 3))
    kv = np.empty((4, 3))
    kww = np.empty((4, 3))
    kth = np.empty((4, nth))
    ps, vs, ws, ths = p.copy(), v.copy(), w.copy(), th.copy()
    Rs = R.copy()
    E = np.empty((3, 3))
    for s in range(4):
        _derivatives(Rs, vs, ws, ths, u, Y, Yinv, mass, com, tau, kp[s], kv[s], kww[s], kth[s])
        kw[s] = ws
        if s < 3:
            a = dt if s == 2 else 0.5 * dt
            for i in range(3):
                ps[i] = p[i] + a * kp[s, i]
                vs[i] = v[i] + a * kv[s, i]
                ws[i] = w[i] + a * kww[s, i]
            for i in range(nth):
                ths[i] = th[i] + a * kth[s, i]
            _exp(a * kw[s, 0], a * kw[s, 1], a * kw[s, 2], E)
            _mat3(R, E, Rs)
    c = dt / 6.0
    for i in range(3):
        p1[i] = p[i] + c * (kp[0, i] + 2 * kp[1, i] + 2 * kp[2, i] + kp[3, i])
        v1[i] = v[i] + c * (kv[0, i] + 2 * kv[1, i] + 2 * kv[2, i] + kv[3, i])
        w1[i] = w[i] + c * (kww[0, i] + 2 * kww[1, i] + 2 * kww[2, i] + kww[3, i])
    for i in range(nth):
        th1[i] = th[i] + c * (kth[0, i] + 2 * kth[1, i] + 2 * kth[2, i] + kth[3, i])
    rw = np.empty(3)
    for i in range(3):
        rw[i] = c * (kw[0, i] + 2 * kw[1, i] + 2 * kw[2, i] + kw[3, i])
    _exp(rw[0], rw[1], rw[2], E)
    _mat3(R, E, R1)


@njit(**_OPT)
def rk4_batch(p, R, v, w, th, u, dt, Y, Yinv, mass, com, tau, p1, R1, v1, w1, th1):
    for k in range(p.shape[0]):
        rk4(p[k], R[k], v[k], w[k], th[k], u[k], dt, Y, Yinv, mass, com, tau, p1[k], R1[k], v1[k], w1[k], th1[k])


@njit(**_OPT)
def _minus(p, R, v, w, th, q, S, a, b, c, out):
    """``(p, R, v, w, th) (-) (q, S, a, b, c)`` in error coordinates ``(dp, log(S^T R), ...)``."""
    M = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            M[i, j] = S[0, i] * R[0, j] + S[1, i] * R[1, j] + S[2, i] * R[2, j]
    phi = np.empty(3)
    so3_log(M, phi)
    nth = th.shape[0]
    for i in range(3):
        out[i] = p[i] - q[i]
        out[3 + i] = phi[i]
        out[6 + i] = v[i] - a[i]
        out[9 + i] = w[i] - b[i]
    for i in range(nth):
        out[12 + i] = th[i] - c[i]


@njit(**_OPT)
def linearize(p, R, v, w, th, u, dt, eps, Y, Yinv, mass, com, tau, A, B, c, nom_p, nom_R, nom_v, nom_w, nom_th):
    """``A = d x+ / d dx``, ``B = d x+ / d du`` of the RK4 map by forward differences in error
    coordinates (``R -> R exp([dphi])``), ``c = x+ (-) x`` of the nominal step."""
    nx, nu = A.shape[0], B.shape[1]
    rk4(p, R, v, w, th, u, dt, Y, Yinv, mass, com, tau, nom_p, nom_R, nom_v, nom_w, nom_th)
    _minus(nom_p, nom_R, nom_v, nom_w, nom_th, p, R, v, w, th, c)
    pp, vp, wp, thp, up = p.copy(), v.copy(), w.copy(), th.copy(), u.copy()
    Rp = R.copy()
    E = np.empty((3, 3))
    p1, v1, w1, th1 = np.empty(3), np.empty(3), np.empty(3), np.empty(th.shape[0])
    R1 = np.empty((3, 3))
    col = np.empty(nx)
    for i in range(nx + nu):
        pp[:], vp[:], wp[:], thp[:], up[:] = p, v, w, th, u
        Rp[:, :] = R
        if i < 3:
            pp[i] += eps
        elif i < 6:
            d = np.zeros(3)
            d[i - 3] = eps
            _exp(d[0], d[1], d[2], E)
            _mat3(R, E, Rp)
        elif i < 9:
            vp[i - 6] += eps
        elif i < 12:
            wp[i - 9] += eps
        elif i < nx:
            thp[i - 12] += eps
        else:
            up[i - nx] += eps
        rk4(pp, Rp, vp, wp, thp, up, dt, Y, Yinv, mass, com, tau, p1, R1, v1, w1, th1)
        _minus(p1, R1, v1, w1, th1, nom_p, nom_R, nom_v, nom_w, nom_th, col)
        if i < nx:
            for r in range(nx):
                A[r, i] = col[r] / eps
        else:
            for r in range(nx):
                B[r, i - nx] = col[r] / eps


@njit(**_OPT)
def condense(A, B, c, C, w, N, AB, s, G, M, H):
    """The horizon's prediction ``dx_k = sum_{j<=k} A^(k-j) B du_j + s_k`` (k = 0..N-1 is
    knot k + 1), the residual rows ``C dx_k`` per input ``G_l = C A^l B``, the stacked
    residual matrix ``M[k, :, j] = G_(k-j)`` (j <= k) and the Gauss-Newton Hessian
    ``H = sum_k M_k^T diag(w) M_k``, built from the block-Toeplitz structure: block
    ``(i, j = i + d)`` is ``sum_(m=0)^(N-1-j) G_(m+d)^T W G_m``, a running sum over ``m``."""
    nx, nu = B.shape
    nr = C.shape[0]
    P = B.copy()
    acc = np.zeros(nx)
    for k in range(N):
        AB[k] = P
        P = A @ P
        acc = A @ acc + c
        s[k] = acc
        G[k] = C @ AB[k]
    M[:] = 0.0
    for k in range(N):
        for j in range(k + 1):
            M[k, :, j * nu:(j + 1) * nu] = G[k - j]
    WG = np.empty((N, nr, nu))
    for k in range(N):
        for r in range(nr):
            WG[k, r] = w[r] * G[k, r]
    for d in range(N):
        run = np.zeros((nu, nu))
        for L in range(N - d):
            run += G[L + d].T @ WG[L]
            j = N - 1 - L
            i = j - d
            H[i * nu:(i + 1) * nu, j * nu:(j + 1) * nu] = run
            if d > 0:
                H[j * nu:(j + 1) * nu, i * nu:(i + 1) * nu] = run.T
