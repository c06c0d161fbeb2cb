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

from umiable_bench.embodiments.ik_kernels import chain_fk_jacobian
from umiable_bench.embodiments.lqr_kernels import box_lqr
from umiable_bench.embodiments.so3_kernels import compose, skew, so3_exp, so3_log
# the tracking cost's residual and its pull-back live in uam_cost_kernels; read here too, so
# that the UAM's module imports one kernel module (the modules it imports enter config_hash)
from umiable_bench.embodiments.uam_cost_kernels import cost_residual, cost_residual_vjp  # noqa: F401

_OPT = dict(cache=True, nogil=True)
_G = -9.81


# A state is stored flat: p (0:3), R row-major (3:12), v (12:15), w (15:18), theta (18:22),
# wrench (22:28); its error coordinates are dp, dphi (R -> R exp([dphi])), dv, dw, dtheta,
# dwrench (22 numbers).
NS, NXE, NTH = 28, 22, 4


@njit(**_OPT)
def _row_dot6(M, i, v):
    """``sum_j M[i, j] v[j]`` over six columns, summed from zero in column order."""
    acc = 0.0
    for j in range(6):
        acc += M[i, j] * v[j]
    return acc


@njit(**_OPT)
def _derivatives(s, u, Y, Yinv, mass, com, com_jac, theta0, tau, tau_f, d):
    """``d = (p', w, v', w', theta', f')`` (the rotation's rate is ``w`` in the body frame):
    ``p' = R v``, ``Y nu' = f + F_gravity(R) - nu x* (Y nu)``,
    ``theta' = (theta_cmd - theta) / tau``, ``f' = (wrench_cmd - f) / tau_f``; gravity acts
    at the centre of mass ``com + com_jac (theta - theta0)``."""
    nu = s[12:18]
    # Y nu and, below, Yinv h: loops (a BLAS call per 6x6 product costs more), in scalars (an
    # array here would be a heap allocation per call, and the model is called ~130 times a tick)
    n0, n1, n2 = _row_dot6(Y, 0, nu), _row_dot6(Y, 1, nu), _row_dot6(Y, 2, nu)
    t0, t1, t2 = _row_dot6(Y, 3, nu), _row_dot6(Y, 4, nu), _row_dot6(Y, 5, nu)
    v0, v1, v2, w0, w1, w2 = nu[0], nu[1], nu[2], nu[3], nu[4], nu[5]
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
    for i in range(6):  # nu' = Yinv h: d[6:12]
        a = 0.0
        for j in range(6):
            a += Yinv[i, j] * h[j]
        d[6 + i] = a
    for i in range(3):
        d[i] = s[3 + 3 * i] * v0 + s[4 + 3 * i] * v1 + s[5 + 3 * i] * v2
        d[3 + i] = nu[3 + i]
    for i in range(NTH):
        d[12 + i] = (u[6 + i] - s[18 + i]) / tau[i]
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
    k, st, cur, comb, E = _rk4_scratch()
    _rk4(s, u, dt, n_sub, Y, Yinv, mass, com, com_jac, theta0, tau, tau_f, out, k, st, cur, comb, E)


@njit(**_OPT)
def _rk4_scratch():
    return np.empty((4, NXE)), np.empty(NS), np.empty(NS), np.empty(NXE), np.empty((3, 3))


@njit(**_OPT)
def _rk4(s, u, dt, n_sub, Y, Yinv, mass, com, com_jac, theta0, tau, tau_f, out, k, st, cur, comb, E):
    """:func:`rk4` on the scratch of :func:`_rk4_scratch` (``cur`` may not be ``s``)."""
    h = dt / n_sub
    cur[:] = s
    for _ in range(n_sub):
        _derivatives(cur, u, Y, Yinv, mass, com, com_jac, theta0, tau, tau_f, k[0])
        _advance(cur, k[0], 0.5 * h, st, E)
        _derivatives(st, u, Y, Yinv, mass, com, com_jac, theta0, tau, tau_f, k[1])
        _advance(cur, k[1], 0.5 * h, st, E)
        _derivatives(st, u, Y, Yinv, mass, com, com_jac, theta0, tau, tau_f, k[2])
        _advance(cur, k[2], h, st, E)
        _derivatives(st, u, Y, Yinv, mass, com, com_jac, theta0, tau, tau_f, k[3])
        for i in range(NXE):
            comb[i] = (k[0, i] + 2.0 * k[1, i] + 2.0 * k[2, i] + k[3, i]) / 6.0
        _advance(cur, comb, h, out, E)
        cur[:] = out


@njit(**_OPT)
def rk4_batch(S, U, dt, n_sub, Y, Yinv, mass, com, com_jac, theta0, tau, tau_f, out):
    for k in range(S.shape[0]):
        rk4(S[k], U[k], dt, n_sub, Y, Yinv, mass, com, com_jac, theta0, tau, tau_f, out[k])


@njit(**_OPT)
def _minus(a, b, out, M, phi):
    """``a (-) b`` in error coordinates ``(dp, log(R_b^T R_a), dv, dw, dtheta, dwrench)``, on a
    3 x 3 and a 3 scratch."""
    for i in range(3):
        for j in range(3):
            M[i, j] = b[3 + i] * a[3 + j] + b[6 + i] * a[6 + j] + b[9 + i] * a[9 + j]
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
    k, st, cur, comb, E = _rk4_scratch()
    M, phi = np.empty((3, 3)), np.empty(3)
    _rk4(s, u, dt, n_sub, Y, Yinv, mass, com, com_jac, theta0, tau, tau_f, nominal, k, st, cur, comb, E)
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
        _rk4(sp, up, dt, n_sub, Y, Yinv, mass, com, com_jac, theta0, tau, tau_f, out, k, st, cur, comb, E)
        _minus(out, nominal, col, M, phi)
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
    # AB[k] = A^k B and s[k] = sum_(i<=k) A^i c, by loops whose innermost runs along a
    # contiguous row (the 22x22 products were BLAS calls, each costing more than its arithmetic)
    for i in range(nx):
        for j in range(nu):
            AB[0, i, j] = B[i, j]
        s[0, i] = c[i]
    for k in range(1, N):
        for i in range(nx):
            for j in range(nu):
                AB[k, i, j] = 0.0
            acc = c[i]
            for m in range(nx):
                a = A[i, m]
                acc += a * s[k - 1, m]
                for j in range(nu):
                    AB[k, i, j] += a * AB[k - 1, m, j]
            s[k, i] = acc
    for k in range(N):
        for r in range(nr):
            for j in range(nu):
                G[k, r, j] = 0.0
            for m in range(nx):
                cv = C[r, m]
                if cv != 0.0:  # C is mostly zeros (identity blocks)
                    for j in range(nu):
                        G[k, r, j] += cv * AB[k, m, j]
    if M.shape[0]:  # (an empty M: the caller works from G, see problem)
        M[:] = 0.0
        for k in range(N):
            for i in range(k + 1):
                j0 = (i // blk) * nu
                for r in range(nr):
                    for j in range(nu):
                        M[k, r, j0 + j] += G[k - i, r, j]
    WG = np.empty((N, nr, nu))
    for k in range(N):
        for r in range(nr):
            for j in range(nu):
                WG[k, r, j] = w[r] * G[k, r, j]
    if blk == 1:
        # every block pair at once, Q[(a, alpha), (b, beta)] = (G_a^T W G_b)[alpha, beta] for
        # a >= b, by one product whose innermost loop runs along a contiguous row of length
        # up to n (it vectorises); then each H block is a running sum along Q's block diagonal
        n = N * nu
        Gf = np.empty((n, nr))
        WGf = np.empty((nr, n))
        for k in range(N):
            for r in range(nr):
                for a in range(nu):
                    Gf[k * nu + a, r] = G[k, r, a]
                    WGf[r, k * nu + a] = WG[k, r, a]
        Q = np.zeros((n, n))
        for p in range(n):
            qmax = (p // nu + 1) * nu
            Qp = Q[p]
            for r in range(nr):
                gv = Gf[p, r]
                Wr = WGf[r]
                for q in range(qmax):
                    Qp[q] += gv * Wr[q]
        run = np.empty((nu, nu))
        for d in range(N):
            run[:] = 0.0
            for L in range(N - d):
                for a in range(nu):
                    for b in range(nu):
                        run[a, b] += Q[(L + d) * nu + a, L * nu + b]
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


@njit(**_OPT)
def _linear_model(s, a, R_a, J_a, dt, n_sub, eps, Y, Yinv, mass, com, com_jac, theta0, tau, tau_f, u_bar, A, B, c,
                  R, C):
    """What every MPC solve starts from, at the flat measured state ``s``: the hover input
    ``u_bar``, the RK4 model linearised about it (``A, B, c``), the base rotation ``R`` and the
    residual rows' Jacobian ``C (18, 22)`` (EE pose by Gauss-Newton, body velocity, joint
    angles, tilt)."""
    # hover: minus gravity's wrench at the base origin, body frame (f = -m R^T g)
    f = np.empty(3)
    for i in range(3):
        f[i] = -mass * s[9 + i] * _G
    u_bar[0], u_bar[1], u_bar[2] = f[0], f[1], f[2]
    u_bar[3] = com[1] * f[2] - com[2] * f[1]
    u_bar[4] = com[2] * f[0] - com[0] * f[2]
    u_bar[5] = com[0] * f[1] - com[1] * f[0]
    for j in range(NTH):
        u_bar[6 + j] = s[18 + j]
    nominal = np.empty(NS)
    linearize(s, u_bar, dt, n_sub, eps, Y, Yinv, mass, com, com_jac, theta0, tau, tau_f, A, B, c, nominal)
    for i in range(3):
        for j in range(3):
            R[i, j] = s[3 + 3 * i + j]
    C[:] = 0.0
    # ee position: dp + R (dphi x a) + R J_p dtheta, i.e. -R [a]x dphi
    Sa = np.empty((3, 3))
    skew(a, Sa)
    for i in range(3):
        C[i, i] = 1.0
        for j in range(3):
            acc = 0.0
            for m in range(3):
                acc += R[i, m] * Sa[m, j]
            C[i, 3 + j] = -acc
            C[3 + i, 3 + j] = R_a[j, i]
        for j in range(NTH):
            acc, acc2 = 0.0, 0.0
            for m in range(3):
                acc += R[i, m] * J_a[m, j]
                acc2 += R_a[m, i] * J_a[3 + m, j]
            C[i, 12 + j] = acc
            C[3 + i, 12 + j] = acc2
    for i in range(10):
        C[6 + i, 6 + i] = 1.0
    # tilt: rows 0, 1 of [z_b]x with z_b = R[2]
    Sz = np.empty((3, 3))
    skew(R[2], Sz)
    for j in range(3):
        C[16, 3 + j] = Sz[0, j]
        C[17, 3 + j] = Sz[1, j]


@njit(**_OPT)
def problem(s, theta_ref, a, R_a, J_a, dt, n_sub, eps, Y, Yinv, mass, com, com_jac, theta0, tau, tau_f,
            w_row, w_u, N, blk, u_lb, u_ub, u_bar, H, G, M, g_fixed, drift, p_ee, R_ee, lb, ub):
    """The condensed QP of one MPC solve from the flat measured state ``s`` (``mpc.py``'s
    :class:`MPCProblem`, whose numpy construction is the reference this must equal): the hover
    input ``u_bar``, the model linearised about it, the residual rows' Jacobian ``C`` (EE pose
    by Gauss-Newton, body velocity, joint angles, tilt), the condensed horizon, the Hessian
    with the input weights, the reference-independent linear term ``g_fixed``, the EE rows'
    drift and the input bounds. ``a, R_a, J_a``: the arm's tcp offset, rotation and Jacobian
    in the body frame at the measured angles (Pinocchio's). ``G (N, 18, 10)``: the residual
    rows per input, ``G_l = C A^l B``; ``M`` the stacked residual matrix, or, with no rows
    (one knot per input only), not built: :func:`linear_term_g` works from ``G``."""
    nx, nu, nr = NXE, u_bar.shape[0], w_row.shape[0]
    if M.shape[0] == 0 and blk != 1:
        raise ValueError("a blocked horizon needs the stacked residual matrix M")
    A, B, c = np.empty((nx, nx)), np.empty((nx, nu)), np.empty(nx)
    R, C = np.empty((3, 3)), np.empty((nr, nx))
    _linear_model(s, a, R_a, J_a, dt, n_sub, eps, Y, Yinv, mass, com, com_jac, theta0, tau, tau_f, u_bar, A, B, c,
                  R, C)
    z0, z1 = R[2, 0], R[2, 1]
    AB, sp = np.empty((N, nx, nu)), np.empty((N, nx))
    condense(A, B, c, C, w_row, N, blk, AB, sp, G, M, H)
    compose(R, s[:3], R_a, a, R_ee, p_ee)
    # the residuals' drift C s_k plus their constant parts; the fixed part of the linear term
    n = H.shape[0]
    for j in range(n):
        g_fixed[j] = 0.0
    r_off = np.empty(nr)
    for k in range(N):
        for r in range(nr):
            acc = 0.0
            for m in range(nx):
                acc += C[r, m] * sp[k, m]
            r_off[r] = acc
        for r in range(6):
            drift[k, r] = r_off[r]
        for r in range(6):
            r_off[6 + r] += s[12 + r]
        for r in range(NTH):
            r_off[12 + r] += s[18 + r] - theta_ref[r]
        r_off[16] += z0
        r_off[17] += z1
        for r in range(6, nr):
            coef = w_row[r] * r_off[r]
            if coef == 0.0:
                continue
            if M.shape[0]:
                for j in range(n):
                    g_fixed[j] += coef * M[k, r, j]
            else:  # M[k, r, i-th input] = G[k - i, r] for i <= k
                for i in range(k + 1):
                    for b in range(nu):
                        g_fixed[i * nu + b] += coef * G[k - i, r, b]
    for i in range(n):
        H[i, i] += w_u[i % nu]
    for i in range(n):
        for j in range(i):
            v = 0.5 * (H[i, j] + H[j, i])
            H[i, j] = v
            H[j, i] = v
    for i in range(n):
        lb[i] = u_lb[i % nu] - u_bar[i % nu]
        ub[i] = u_ub[i % nu] - u_bar[i % nu]


@njit(**_OPT)
def _ee_residual(p_ee, R_ee, p_ref, R_ref, r0):
    """``r0 (6) = (p_ee - p_ref, e_R)`` with ``e_R = 1/2 vee(R_ref^T R_ee - R_ee^T R_ref)``
    (``geometry.rotation_error``)."""
    for i in range(3):
        r0[i] = p_ee[i] - p_ref[i]
    # the off-diagonal entries of E = R_ref^T R that e_R reads (no array: a call per knot)
    r0[3] = 0.5 * (_col_dot3(R_ref, 2, R_ee, 1) - _col_dot3(R_ref, 1, R_ee, 2))
    r0[4] = 0.5 * (_col_dot3(R_ref, 0, R_ee, 2) - _col_dot3(R_ref, 2, R_ee, 0))
    r0[5] = 0.5 * (_col_dot3(R_ref, 1, R_ee, 0) - _col_dot3(R_ref, 0, R_ee, 1))


@njit(**_OPT)
def _col_dot3(A, i, B, j):
    """``(A^T B)[i, j]``, summed from zero over the rows in order."""
    acc = 0.0
    for m in range(3):
        acc += A[m, i] * B[m, j]
    return acc


@njit(**_OPT)
def linear_term(g_fixed, G, M, w_row, p_ee, R_ee, drift, p_ref, R_ref, g):
    """``g = g_fixed + G_ee r_ee0``: the QP's linear term for references ``p_ref (N, 3)``,
    ``R_ref (N, 3, 3)``, with ``r_ee0 = (p_ee - p_ref, e_R(R_ee, R_ref)) + drift`` and
    ``e_R = 1/2 vee(R_ref^T R - R^T R_ref)`` (``geometry.rotation_error``); from ``M`` or,
    where it has no rows, from ``G`` (one knot per input)."""
    N, nu, n = G.shape[0], G.shape[2], g.shape[0]
    for j in range(n):
        g[j] = g_fixed[j]
    r0 = np.empty(6)
    for k in range(N):
        _ee_residual(p_ee, R_ee, p_ref[k], R_ref[k], r0)
        for r in range(6):
            coef = w_row[r] * (r0[r] + drift[k, r])
            if M.shape[0]:
                for j in range(n):
                    g[j] += coef * M[k, r, j]
            else:
                for i in range(k + 1):
                    for b in range(nu):
                        g[i * nu + b] += coef * G[k - i, r, b]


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
def measured_state(qpos, qvel, act, qa, da, arm_qadr, wrench_actadr, s):
    """The flat state ``s (28)`` from MuJoCo's ``qpos``, ``qvel`` and actuator states: base
    position, rotation (from the normalised wxyz quaternion), linear velocity turned into the
    body frame (MuJoCo's free joint: world-frame linear, body-frame angular velocity), body
    rate, arm angles and the rotors' wrench (``UAM.measured_state`` is the reference)."""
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
    for j in range(6):
        s[22 + j] = act[wrench_actadr[j]]


@njit(**_OPT)
def tick(s, theta_ref, kind, axis, place_R, place_p, tool_R, tool_p, dt, n_sub, eps, Y, Yinv, mass, com, com_jac,
         theta0, tau, tau_f, w_row, w_u, u_lb, u_ub, p_ref, R_ref, active, u_bar, du, tol, pdas_iter):
    """The 50 Hz MPC solve in one call, on the horizon's stages: the arm's kinematics at the
    measured angles (``ik_kernels.chain_fk_jacobian`` on the chain ``kind .. tool_p``), the
    model linearised about the hover input (:func:`_linear_model`, as :func:`problem` builds
    it), the stage costs ``Q = C^T W C`` and ``q_k = C^T W rho_k`` with ``rho_k`` knot k's
    residual at the linearisation point for the reference ``p_ref, R_ref (N, ...)`` (what the
    condensed QP's linear term holds), and the box-bounded LQ problem solved by
    ``lqr_kernels.box_lqr`` from the active set ``active (N, 10)``. Writes ``u_bar (10)`` and
    the input deviations ``du (N, 10)`` (the condensed QP's solution, reshaped); returns
    ``box_lqr``'s status."""
    N, nu = du.shape
    nx, nr, nth = NXE, w_row.shape[0], theta_ref.shape[0]
    a, R_a, J_a = np.empty(3), np.empty((3, 3)), np.empty((6, nth))
    chain_fk_jacobian(s[18:18 + nth], kind, axis, place_R, place_p, tool_R, tool_p, a, R_a, J_a)
    A, B, c = np.empty((nx, nx)), np.empty((nx, nu)), np.empty(nx)
    R, C = np.empty((3, 3)), np.empty((nr, nx))
    _linear_model(s, a, R_a, J_a, dt, n_sub, eps, Y, Yinv, mass, com, com_jac, theta0, tau, tau_f, u_bar, A, B, c,
                  R, C)
    p_ee, R_ee = np.empty(3), np.empty((3, 3))
    compose(R, s[:3], R_a, a, R_ee, p_ee)
    WC = np.empty((nr, nx))
    for r in range(nr):
        for j in range(nx):
            WC[r, j] = w_row[r] * C[r, j]
    Q = np.zeros((nx, nx))
    for r in range(nr):
        for i in range(nx):
            cri = C[r, i]
            if cri != 0.0:
                for j in range(nx):
                    Q[i, j] += cri * WC[r, j]
    q = np.zeros((N + 1, nx))
    rho = np.empty(nr)
    for r in range(6):
        rho[6 + r] = s[12 + r]
    for r in range(nth):
        rho[12 + r] = s[18 + r] - theta_ref[r]
    rho[16], rho[17] = R[2, 0], R[2, 1]
    for k in range(1, N + 1):
        _ee_residual(p_ee, R_ee, p_ref[k - 1], R_ref[k - 1], rho)
        for r in range(nr):
            for j in range(nx):
                q[k, j] += rho[r] * WC[r, j]
    lo, hi = np.empty((N, nu)), np.empty((N, nu))
    for k in range(N):
        for i in range(nu):
            lo[k, i] = u_lb[i] - u_bar[i]
            hi[k, i] = u_ub[i] - u_bar[i]
    return box_lqr(A, B, c, Q, q, w_u, lo, hi, active, du, tol, pdas_iter)


@njit(**_OPT)
def tick_command(s, theta_ref, kind, axis, place_R, place_p, tool_R, tool_p, dt, n_sub, eps, Y, Yinv, mass, com,
                 com_jac, theta0, tau, tau_f, w_row, w_u, u_lb, u_ub, grid_p, grid_R, k0, m, p_ref, R_ref, active,
                 u_bar, du, tol, pdas_iter, scale, u_seq, ctrl, act_wrench, act_arm):
    """``UAM.control``'s stage-wise tick and its command in one call, operation for operation:
    the knots ``k0 + m j`` (``j = 1..N``, held at the grid's end; ``Reference.knots``) read
    from the reference's 50 Hz grid ``grid_p, grid_R`` into ``p_ref, R_ref``, :func:`tick`,
    and, when it solved with a finite solution, the command: ``du`` rounded as numpy's
    ``round`` does (``rint(du scale) / scale``), ``u_seq = u_bar + du``, its first input
    clipped to ``[u_lb, u_ub]`` as ``np.clip`` does and written to ``ctrl`` (the wrench's
    actuators, then the arm's). Returns :func:`tick`'s status (``lqr_kernels.OK`` and its
    failures, all >= 0) or -1 where the solution is not finite; nothing is written to
    ``u_seq`` or ``ctrl`` unless it is ``OK``. (No named constant for -1: a public constant
    of a module the UAM imports enters its ``config_hash``.)"""
    N, n_grid = p_ref.shape[0], grid_p.shape[0]
    for j in range(N):
        k = min(k0 + m * (j + 1), n_grid - 1)
        for a in range(3):
            p_ref[j, a] = grid_p[k, a]
            for b in range(3):
                R_ref[j, a, b] = grid_R[k, a, b]
    status = tick(s, theta_ref, kind, axis, place_R, place_p, tool_R, tool_p, dt, n_sub, eps, Y, Yinv, mass, com,
                  com_jac, theta0, tau, tau_f, w_row, w_u, u_lb, u_ub, p_ref, R_ref, active, u_bar, du, tol, pdas_iter)
    if status != 0:
        return status
    n_in, nu = du.shape
    for k in range(n_in):
        for i in range(nu):
            if not np.isfinite(du[k, i]):
                return -1
    for k in range(n_in):
        for i in range(nu):
            u_seq[k, i] = u_bar[i] + np.rint(du[k, i] * scale) / scale
    n_w = act_wrench.shape[0]
    for i in range(nu):
        v = u_seq[0, i]
        v = v if v > u_lb[i] else u_lb[i]  # np.clip: maximum, then minimum, each keeping its
        v = v if v < u_ub[i] else u_ub[i]  # second operand on a tie
        if i < n_w:
            ctrl[act_wrench[i]] = v
        else:
            ctrl[act_arm[i - n_w]] = v
    return 0
