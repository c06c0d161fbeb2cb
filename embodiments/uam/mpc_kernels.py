"""The UAM's whole-body MPC, compiled (numba): the condensing of the linearised horizon
(:func:`condense`), the condensed QP from the measured state (:func:`problem`, its linear term
for a reference: :func:`linear_term`), and the 50 Hz tick on the horizon's stages (:func:`tick`:
the linear model, the stage costs and the Riccati active-set solve, ``lqr_kernels.box_lqr``;
:func:`tick_command`: the knots off the reference's grid, the tick and the command). The
mathematics is documented in ``mpc.py``; this file only executes it, in float64 without
fast-math."""
from __future__ import annotations

from collections import namedtuple

import numpy as np
from numba import njit

from umiable_bench.embodiments.kinematics_kernels import chain_fk_jacobian, compose
from umiable_bench.embodiments.uam.lqr_kernels import box_lqr, first_gain
from umiable_bench.embodiments.uam.model_kernels import NS, NXE, NTH, _G, linearize
from umiable_bench.so3 import skew_into

_OPT = dict(cache=True, nogil=True)

# The 50 Hz tick's constant configuration (``UAM.bind``): the knot spacing ``dt``, the model's
# RK4 substeps per knot and its finite-difference step, the residual rows' and the inputs'
# weights, the input bounds, the stage-wise solve's tolerance and iteration cap, and the
# command's rounding scale (``10 ** COMMAND_DECIMALS``).
TickConfig = namedtuple("TickConfig", "dt n_sub eps w_row w_u u_lb u_ub tol pdas_iter command_scale")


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
def _linear_model(s, a, R_a, J_a, dt, n_sub, eps, dyn, u_bar, A, B, c, R, C):
    """What every MPC solve starts from, at the flat measured state ``s``: the hover input
    ``u_bar``, the RK4 model linearised about it (``A, B, c``), the base rotation ``R`` and the
    residual rows' Jacobian ``C (18, 22)`` (EE pose by Gauss-Newton, body velocity, joint
    angles, tilt); ``dyn``: the model's ``model_kernels.Dynamics``."""
    mass, com = dyn.mass, dyn.com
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
    linearize(s, u_bar, dt, n_sub, eps, dyn, A, B, c, nominal)
    for i in range(3):
        for j in range(3):
            R[i, j] = s[3 + 3 * i + j]
    C[:] = 0.0
    # ee position: dp + R (dphi x a) + R J_p dtheta, i.e. -R [a]x dphi
    Sa = np.empty((3, 3))
    skew_into(a, Sa)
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
    skew_into(R[2], Sz)
    for j in range(3):
        C[16, 3 + j] = Sz[0, j]
        C[17, 3 + j] = Sz[1, j]

@njit(**_OPT)
def problem(s, theta_ref, a, R_a, J_a, dt, n_sub, eps, dyn, w_row, w_u, N, blk, u_lb, u_ub, u_bar, H, G, M, g_fixed,
            drift, p_ee, R_ee, lb, ub):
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
    _linear_model(s, a, R_a, J_a, dt, n_sub, eps, dyn, u_bar, A, B, c, R, C)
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
def _stage_cost(C, w_row):
    """``W C`` and the stage cost's Hessian ``Q = C^T W C`` (``W = diag(w_row)``)."""
    nr, nx = C.shape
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
    return WC, Q

@njit(**_OPT)
def wrench_sag(s, chain, dyn, cfg, N, tick_dt, tick_sub, wrench, every, out):
    """The end effector's closed-loop response to a constant external body wrench ``wrench
    (6)`` at the base origin, which the controller does not model: ``out (K, 6)``, the EE
    residual's shift (position, rotation; the residual rows' Gauss-Newton Jacobian) after every
    ``every``-th tick of ``tick_dt`` (``tick_sub`` RK4 substeps), K = ``out.shape[0]``. To first order about the measured
    state ``s``: the tick's model and stage costs (:func:`tick`'s, ``cfg`` its
    :data:`TickConfig`, ``N`` its knots), its first stage's feedback gain ``K0``
    (``lqr_kernels.first_gain``), and the 50 Hz closed loop ``x+ = (A - B K0) x + E wrench``
    on the model linearised over one tick, ``E`` the wrench's column of it (the rotors' wrench
    and its command moved together). Returns False where the gain does not exist (``out`` is
    then zero)."""
    dt, n_sub, eps, w_row, w_u = cfg.dt, cfg.n_sub, cfg.eps, cfg.w_row, cfg.w_u
    nx, nth = NXE, NTH
    nu = 6 + nth
    a, R_a, J_a = np.empty(3), np.empty((3, 3)), np.empty((6, nth))
    chain_fk_jacobian(s[18:18 + nth], chain, a, R_a, J_a)
    A, B, c, u_bar = np.empty((nx, nx)), np.empty((nx, nu)), np.empty(nx), np.empty(nu)
    R, C = np.empty((3, 3)), np.empty((w_row.shape[0], nx))
    _linear_model(s, a, R_a, J_a, dt, n_sub, eps, dyn, u_bar, A, B, c, R, C)
    _, Q = _stage_cost(C, w_row)
    K0 = np.empty((nu, nx))
    out[:] = 0.0
    if not first_gain(A, B, Q, w_u, N, K0):
        return False
    # one tick of the model: A, B again, over tick_dt
    nominal = np.empty(NS)
    linearize(s, u_bar, tick_dt, tick_sub, eps, dyn, A, B, c, nominal)
    e = np.zeros(nx)
    for r in range(16):  # the wrench's column: the rotor wrench's state and command together
        for j in range(6):
            e[r] += (A[r, 16 + j] + B[r, j]) * wrench[j]
    Acl = A.copy()
    for r in range(nx):
        for j in range(nx):
            acc = 0.0
            for i in range(nu):
                acc += B[r, i] * K0[i, j]
            Acl[r, j] -= acc
    x, nxt = np.zeros(nx), np.empty(nx)
    for t in range(out.shape[0] * every):
        for r in range(nx):
            acc = e[r]
            for j in range(nx):
                acc += Acl[r, j] * x[j]
            nxt[r] = acc
        x[:] = nxt
        if (t + 1) % every == 0:
            k = (t + 1) // every - 1
            for r in range(6):
                acc = 0.0
                for j in range(nx):
                    acc += C[r, j] * x[j]
                out[k, r] = acc
    return True

@njit(**_OPT)
def tick(s, theta_ref, chain, dyn, cfg, p_ref, R_ref, active, u_bar, du):
    """The 50 Hz MPC solve in one call, on the horizon's stages: the arm's kinematics at the
    measured angles (``kinematics_kernels.chain_fk_jacobian`` on the arm's ``chain``), the
    model linearised about the hover input (:func:`_linear_model`, as :func:`problem` builds
    it), the stage costs ``Q = C^T W C`` and ``q_k = C^T W rho_k`` with ``rho_k`` knot k's
    residual at the linearisation point for the reference ``p_ref, R_ref (N, ...)`` (what the
    condensed QP's linear term holds), and the box-bounded LQ problem solved by
    ``lqr_kernels.box_lqr`` from the active set ``active (N, 10)``. Writes ``u_bar (10)`` and
    the input deviations ``du (N, 10)`` (the condensed QP's solution, reshaped); returns
    ``box_lqr``'s status. ``dyn``: the model's ``model_kernels.Dynamics``; ``cfg``: the tick's
    :data:`TickConfig`."""
    dt, n_sub, eps, w_row, w_u, u_lb, u_ub, tol, pdas_iter, _ = cfg
    N, nu = du.shape
    nx, nr, nth = NXE, w_row.shape[0], theta_ref.shape[0]
    a, R_a, J_a = np.empty(3), np.empty((3, 3)), np.empty((6, nth))
    chain_fk_jacobian(s[18:18 + nth], chain, a, R_a, J_a)
    A, B, c = np.empty((nx, nx)), np.empty((nx, nu)), np.empty(nx)
    R, C = np.empty((3, 3)), np.empty((nr, nx))
    _linear_model(s, a, R_a, J_a, dt, n_sub, eps, dyn, u_bar, A, B, c, R, C)
    p_ee, R_ee = np.empty(3), np.empty((3, 3))
    compose(R, s[:3], R_a, a, R_ee, p_ee)
    WC, Q = _stage_cost(C, w_row)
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
def tick_command(s, theta_ref, chain, dyn, cfg, grid_p, grid_R, k0, m, p_ref, R_ref, active, u_bar, du, u_seq, ctrl,
                 act_wrench, act_arm):
    """``UAM.control``'s stage-wise tick and its command in one call, operation for operation:
    the knots ``k0 + m j`` (``j = 1..N``, held at the grid's end; ``Reference.knots``) read
    from the reference's 50 Hz grid ``grid_p, grid_R`` into ``p_ref, R_ref``, :func:`tick`,
    and, when it solved with a finite solution, the command: ``du`` rounded as numpy's
    ``round`` does (``rint(du scale) / scale``, ``scale = cfg.command_scale``), ``u_seq = u_bar + du``, its first input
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
    status = tick(s, theta_ref, chain, dyn, cfg, p_ref, R_ref, active, u_bar, du)
    if status != 0:
        return status
    n_in, nu = du.shape
    scale, u_lb, u_ub = cfg.command_scale, cfg.u_lb, cfg.u_ub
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
