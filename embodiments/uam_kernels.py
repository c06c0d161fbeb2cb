"""Compiled inner loops of the UAM's MPC (numba): the RK4 step of the model, its
finite-difference linearisation, and the condensing of the linearised horizon.

At 50 Hz the MPC linearises the model and condenses a 16-knot horizon at every tick; as
numpy, those were some hundreds of operations on arrays of a few dozen numbers, and their
interpreter overhead (about 1.5 ms a tick) kept the UAM's simulation below 10x real time.
The mathematics is documented in ``uam_model.py`` (the model) and ``mpc.py`` (the QP); this
file only executes it, in float64 without fast-math (the SO(3) helpers are ``so3_kernels``'s).
"""
from __future__ import annotations

import numpy as np
from numba import njit

from umiable_bench.embodiments.so3_kernels import so3_exp, so3_log

_OPT = dict(cache=True, nogil=True)
_G = -9.81


# A state is stored flat: p (0:3), R row-major (3:12), v (12:15), w (15:18), theta (18:22),
# wrench (22:28); its error coordinates are dp, dphi (R -> R exp([dphi])), dv, dw, dtheta,
# dwrench (22 numbers).
NS, NXE, NTH = 28, 22, 4


@njit(**_OPT)
def _derivatives(s, u, Y, Yinv, mass, com, com_jac, theta0, tau, tau_f, d):
    """``d = (p', w, v', w', theta', f')`` (the rotation's rate is ``w`` in the body frame):
    ``p' = R v``, ``Y nu' = f + F_gravity(R) - nu x* (Y nu)``,
    ``theta' = (theta_cmd - theta) / tau``, ``f' = (wrench_cmd - f) / tau_f``; gravity acts
    at the centre of mass ``com + com_jac (theta - theta0)``."""
    nu = s[12:18]
    F = Y @ nu
    n0, n1, n2, t0, t1, t2 = F[0], F[1], F[2], F[3], F[4], F[5]
    v0, v1, v2, w0, w1, w2 = nu[0], nu[1], nu[2], nu[3], nu[4], nu[5]
    # weight in the body frame: m R^T g (R[2, i] is s[9 + i]); its moment about the base: com x f
    f0, f1, f2 = mass * s[9] * _G, mass * s[10] * _G, mass * s[11] * _G
    c0, c1, c2 = com[0], com[1], com[2]
    for j in range(NTH):
        dth = s[18 + j] - theta0[j]
        c0 += com_jac[0, j] * dth
        c1 += com_jac[1, j] * dth
        c2 += com_jac[2, j] * dth
    h = np.empty(6)
    h[0] = s[22] + f0 - (w1 * n2 - w2 * n1)
    h[1] = s[23] + f1 - (w2 * n0 - w0 * n2)
    h[2] = s[24] + f2 - (w0 * n1 - w1 * n0)
    h[3] = s[25] + (c1 * f2 - c2 * f1) - (v1 * n2 - v2 * n1) - (w1 * t2 - w2 * t1)
    h[4] = s[26] + (c2 * f0 - c0 * f2) - (v2 * n0 - v0 * n2) - (w2 * t0 - w0 * t2)
    h[5] = s[27] + (c0 * f1 - c1 * f0) - (v0 * n1 - v1 * n0) - (w0 * t1 - w1 * t0)
    acc = Yinv @ h
    for i in range(3):
        d[i] = s[3 + 3 * i] * v0 + s[4 + 3 * i] * v1 + s[5 + 3 * i] * v2
        d[3 + i] = nu[3 + i]
        d[6 + i] = acc[i]
        d[9 + i] = acc[3 + i]
    for i in range(NTH):
        d[12 + i] = (u[6 + i] - s[18 + i]) / tau[i]
    for i in range(6):
        d[16 + i] = (u[i] - s[22 + i]) / tau_f


@njit(**_OPT)
def _advance(s, d, a, out):
    """``out = s (+) a d`` with the rotation advanced as ``R exp([a w])``."""
    E = np.empty((3, 3))
    so3_exp(a * d[3], a * d[4], a * d[5], E)
    for i in range(3):
        out[i] = s[i] + a * d[i]
        for j in range(3):
            out[3 + 3 * i + j] = s[3 + 3 * i] * E[0, j] + s[4 + 3 * i] * E[1, j] + s[5 + 3 * i] * E[2, j]
    for i in range(12, NS):
        out[i] = s[i] + a * d[i - 6]


@njit(**_OPT)
def rk4(s, u, dt, n_sub, Y, Yinv, mass, com, com_jac, theta0, tau, tau_f, out):
    """``n_sub`` RK4 steps of ``dt / n_sub`` (the rotor and servo lags are stiff for the cost's
    coarse knots); the rotation advances by the exponential of the RK4-weighted body rate,
    each stage's rotation by that stage's rate."""
    h = dt / n_sub
    k = np.empty((4, NXE))
    st = np.empty(NS)
    cur = s.copy()
    comb = np.empty(NXE)
    for _ in range(n_sub):
        _derivatives(cur, u, Y, Yinv, mass, com, com_jac, theta0, tau, tau_f, k[0])
        _advance(cur, k[0], 0.5 * h, st)
        _derivatives(st, u, Y, Yinv, mass, com, com_jac, theta0, tau, tau_f, k[1])
        _advance(cur, k[1], 0.5 * h, st)
        _derivatives(st, u, Y, Yinv, mass, com, com_jac, theta0, tau, tau_f, k[2])
        _advance(cur, k[2], h, st)
        _derivatives(st, u, Y, Yinv, mass, com, com_jac, theta0, tau, tau_f, k[3])
        for i in range(NXE):
            comb[i] = (k[0, i] + 2.0 * k[1, i] + 2.0 * k[2, i] + k[3, i]) / 6.0
        _advance(cur, comb, h, out)
        cur[:] = out


@njit(**_OPT)
def rk4_batch(S, U, dt, n_sub, Y, Yinv, mass, com, com_jac, theta0, tau, tau_f, out):
    for k in range(S.shape[0]):
        rk4(S[k], U[k], dt, n_sub, Y, Yinv, mass, com, com_jac, theta0, tau, tau_f, out[k])


@njit(**_OPT)
def minus(a, b, out):
    """``a (-) b`` in error coordinates ``(dp, log(R_b^T R_a), dv, dw, dtheta, dwrench)``."""
    M = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            M[i, j] = b[3 + i] * a[3 + j] + b[6 + i] * a[6 + j] + b[9 + i] * a[9 + j]
    phi = np.empty(3)
    so3_log(M, phi)
    for i in range(3):
        out[i] = a[i] - b[i]
        out[3 + i] = phi[i]
    for i in range(12, NS):
        out[i - 6] = a[i] - b[i]


@njit(**_OPT)
def linearize(s, u, dt, n_sub, eps, Y, Yinv, mass, com, com_jac, theta0, tau, tau_f, A, B, c, nominal):
    """``A = d x+ / d dx``, ``B = d x+ / d du`` of the RK4 map by forward differences in error
    coordinates, ``c = x+ (-) x`` of the nominal step (written to ``nominal``)."""
    nu = B.shape[1]
    rk4(s, u, dt, n_sub, Y, Yinv, mass, com, com_jac, theta0, tau, tau_f, nominal)
    minus(nominal, s, c)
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
            _advance(s, d, 1.0, sp)  # s (+) eps e_i
        else:
            sp[:] = s
            up[i - NXE] += eps
        rk4(sp, up, dt, n_sub, Y, Yinv, mass, com, com_jac, theta0, tau, tau_f, out)
        minus(out, nominal, col)
        for r in range(NXE):
            if i < NXE:
                A[r, i] = col[r] / eps
            else:
                B[r, i - NXE] = col[r] / eps


@njit(**_OPT)
def condense(A, B, c, C, w, N, blk, AB, s, G, M, H):
    """The horizon's prediction ``dx_k = sum_(i<=k) A^(k-i) B du_(i // blk) + s_k`` (k = 0..N-1
    is knot k + 1; each input is held for ``blk`` knots), the residual rows ``C dx_k`` per input
    ``G_l = C A^l B``, the stacked residual matrix ``M[k, :, j] = sum_(i in block j, i <= k)
    G_(k-i)`` and the Gauss-Newton Hessian ``H = sum_k M_k^T diag(w) M_k``. Without blocking
    (``blk = 1``) H is built from its block-Toeplitz structure: block ``(i, j = i + d)`` is
    ``sum_(m=0)^(N-1-j) G_(m+d)^T W G_m``, a running sum over ``m``; with blocking, knot by
    knot over the inputs that reach it."""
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
        for i in range(k + 1):
            j = i // blk
            M[k, :, j * nu:(j + 1) * nu] += G[k - i]
    WG = np.empty((N, nr, nu))
    for k in range(N):
        for r in range(nr):
            WG[k, r] = w[r] * G[k, r]
    if blk == 1:
        run = np.empty((nu, nu))
        for d in range(N):
            run[:] = 0.0
            for L in range(N - d):
                Ga, Wb = G[L + d], WG[L]
                for a in range(nu):
                    for b in range(nu):
                        acc_ab = 0.0
                        for r in range(nr):
                            acc_ab += Ga[r, a] * Wb[r, b]
                        run[a, b] += acc_ab
                j = N - 1 - L
                i = j - d
                for a in range(nu):
                    for b in range(nu):
                        H[i * nu + a, j * nu + b] = run[a, b]
                        H[j * nu + b, i * nu + a] = run[a, b]
        return
    H[:] = 0.0
    Mk = np.empty((nr, M.shape[2]))
    for k in range(N):
        m = (k // blk + 1) * nu  # inputs after knot k's block do not reach it
        Mk[:, :m] = M[k, :, :m]
        WM = np.empty((nr, m))
        for r in range(nr):
            WM[r] = w[r] * Mk[r, :m]
        H[:m, :m] += np.ascontiguousarray(Mk[:, :m].T) @ WM
