"""The UR10e's tracking cost and its exact gradient, compiled (numba), in the pieces
``UR10e.tracking_cost_grad`` chains around the controller's rollout (``ik.py``): the reference
sampled from the actions (:func:`sample_reference`), the cost at the waypoints
(:func:`waypoint_cost`), the rollout's adjoint (:func:`rollout_vjp`: the QPs' active-set
sensitivity, the Jacobian's own derivative, the SO(3) log's Jacobians, the bounds that move
with q and with the previous step), and the pull-back through the slerp-sampled reference
(:func:`reference_vjp`) to the actions (:func:`actions_vjp`). The mathematics is documented in
``ik.py``. Everything is float64 without fast-math (tests hold the gradient to finite
differences and to torch's autograd through the same rollout)."""
from __future__ import annotations

import numpy as np
from numba import njit

from umiable_bench.embodiments.box_qp import FREE, LOWER, vjp_one
from umiable_bench.embodiments.ur10e.ik_kernels import BOUND_JOINT, BOUND_ACCEL
from umiable_bench.so3 import (NORM_FLOOR, exp_into, left_jacobian, left_jacobian_inverse, log_into, rot6d_columns,
                               rot6d_columns_vjp, skew_into)

_OPT = dict(cache=True, nogil=True)


@njit(**_OPT)
def _jacobian_derivative(J, y, K):
    """``K = d(J(q) y)/dq (6, n)`` for fixed ``y (n,)``, from the Jacobian ``J (6, n)`` of a
    serial revolute chain ordered base to tip. Joint j turns every later column rigidly and
    moves the tcp, so column j of K is
    ``[z_j x sum_{i>j} y_i Jlin_i + (sum_{i<=j} y_i z_i) x Jlin_j ; z_j x sum_{i>j} y_i z_i]``
    with ``z_i = Jang_i``."""
    n = J.shape[1]
    tot = np.zeros(3)
    for i in range(n):
        for r in range(3):
            tot[r] += y[i] * J[r, i]
    upto_z = np.zeros(3)
    tot_z = np.zeros(3)
    for i in range(n):
        for r in range(3):
            tot_z[r] += y[i] * J[3 + r, i]
    after_J = tot.copy()
    for j in range(n):
        z0, z1, z2 = J[3, j], J[4, j], J[5, j]
        for r in range(3):
            upto_z[r] += y[j] * J[3 + r, j]
            after_J[r] -= y[j] * J[r, j]
        az0, az1, az2 = tot_z[0] - upto_z[0], tot_z[1] - upto_z[1], tot_z[2] - upto_z[2]
        a0, a1, a2 = after_J[0], after_J[1], after_J[2]
        l0, l1, l2 = J[0, j], J[1, j], J[2, j]
        u0, u1, u2 = upto_z[0], upto_z[1], upto_z[2]
        K[0, j] = z1 * a2 - z2 * a1 + u1 * l2 - u2 * l1
        K[1, j] = z2 * a0 - z0 * a2 + u2 * l0 - u0 * l2
        K[2, j] = z0 * a1 - z1 * a0 + u0 * l1 - u1 * l0
        K[3, j] = z1 * az2 - z2 * az1
        K[4, j] = z2 * az0 - z0 * az2
        K[5, j] = z0 * az1 - z1 * az0

@njit(**_OPT)
def rollout_vjp(W, mu, H_t, q_J, dq, e, phi, R_ref, active, kind_lo, kind_hi, J_next, R_next,
                x_bar, R_bar, p_bar, Rr_bar):
    """Reverse pass of the whole rollout (tape arrays are ``(T, B, ...)``, ``H_t`` the QPs'
    Hessians of the forward pass; the cotangents ``x_bar (B, T, 3)``, ``R_bar (B, T, 3, 3)``
    in, ``p_bar``, ``Rr_bar`` out, same layout). Step by step it is
    ``VelocityLimitedIK.rollout_vjp``'s documented chain. Two cotangents run backwards:
    ``q_bar`` of the configuration and ``d_bar`` of the previous step (through the
    acceleration bounds, which are that step plus or minus a constant)."""
    T, B, _, n = q_J.shape
    K1 = np.empty((6, n))
    K2 = np.empty((6, n))
    Jl = np.empty((3, 3))
    q_bar = np.zeros(n)
    d_bar = np.zeros(n)
    d_next = np.zeros(n)
    x_sol = np.empty(n)
    g_bar = np.empty(n)
    b_bar = np.empty(n)
    qb = np.empty(n)
    WJy = np.empty(6)
    rhs = np.empty(6)
    a = np.empty(3)
    M = np.empty((3, 3))
    y = np.empty(n)
    eta = np.empty(3)
    Sx = np.empty((3, 3))
    for b in range(B):
        q_bar[:] = 0.0
        d_bar[:] = 0.0
        for t in range(T - 1, -1, -1):
            Jn, Rn = J_next[t, b], R_next[t, b]
            # the cost's pull on q_t through x(q_t) and R(q_t): a(R_bar Rn^T), a(M) = vee(M - M^T)
            for i in range(3):
                for j in range(3):
                    s = 0.0
                    for k in range(3):
                        s += R_bar[b, t, i, k] * Rn[j, k]
                    M[i, j] = s
            a[0] = M[2, 1] - M[1, 2]
            a[1] = M[0, 2] - M[2, 0]
            a[2] = M[1, 0] - M[0, 1]
            for j in range(n):
                s = 0.0
                for r in range(3):
                    s += Jn[r, j] * x_bar[b, t, r] + Jn[3 + r, j] * a[r]
                q_bar[j] += s
            J = q_J[t, b]
            # q_{t+1} = q_t + dq_t, and dq_t bounds step t+1's acceleration box
            for i in range(n):
                x_sol[i] = q_bar[i] + d_bar[i]
            vjp_one(H_t[t, b], active[t, b], x_sol, g_bar, b_bar)
            # y = -g_bar; K1 = d(J dq)/dq, K2 = d(J y)/dq
            _jacobian_derivative(J, dq[t, b], K1)
            for i in range(n):
                y[i] = -g_bar[i]
            _jacobian_derivative(J, y, K2)
            for r in range(6):
                s1 = 0.0
                s2 = 0.0
                for i in range(n):
                    s1 += J[r, i] * y[i]
                    s2 += J[r, i] * dq[t, b, i]
                WJy[r] = W[r] * s1
                rhs[r] = W[r] * e[t, b, r] - W[r] * s2  # W e - W J dq
            for j in range(n):
                s = q_bar[j] + mu * g_bar[j]
                for r in range(6):
                    s += -K1[r, j] * WJy[r] + K2[r, j] * rhs[r]
                # bounds that are joint limits move with q, acceleration bounds with dq_{t-1}
                d_next[j] = 0.0
                if active[t, b, j] != FREE:
                    kind = kind_lo[t, b, j] if active[t, b, j] == LOWER else kind_hi[t, b, j]
                    if kind == BOUND_JOINT:
                        s -= b_bar[j]
                    elif kind == BOUND_ACCEL:
                        d_next[j] = b_bar[j]
                for r in range(3):
                    s -= J[r, j] * WJy[r]
                qb[j] = s
            # the error e(q, ref): e_bar = W J y; the position part goes to p_ref
            for r in range(3):
                p_bar[b, t, r] = WJy[r]
            left_jacobian_inverse(phi[t, b], Jl)
            er = WJy[3:]
            for j in range(n):
                s = 0.0
                for i in range(3):
                    u = 0.0
                    for k in range(3):
                        u += Jl[i, k] * er[k]
                    s += J[3 + i, j] * u
                qb[j] -= s
            for k in range(3):
                s = 0.0
                for i in range(3):
                    s += Jl[i, k] * er[i]
                eta[k] = s
            # Rr_bar = 0.5 [eta]x R_ref
            skew_into(eta, Sx)
            for i in range(3):
                for j in range(3):
                    s = 0.0
                    for k in range(3):
                        s += Sx[i, k] * R_ref[t, b, k, j]
                    Rr_bar[b, t, i, j] = 0.5 * s
            q_bar[:] = qb
            d_bar[:] = d_next

@njit(**_OPT)
def _body_cotangent(R, G, out):
    """The cotangent of a rotation ``R`` as a body-frame vector, from its matrix cotangent
    ``G``: ``<G, R [w]x> = out . w``, i.e. ``out = vee(R^T G - G^T R)``."""
    A = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            A[i, j] = R[0, i] * G[0, j] + R[1, i] * G[1, j] + R[2, i] * G[2, j]
    out[0] += A[2, 1] - A[1, 2]
    out[1] += A[0, 2] - A[2, 0]
    out[2] += A[1, 0] - A[0, 1]

@njit(**_OPT)
def _knot(j, substeps):
    """Knot ``j`` of the sampled reference: its segment (from pose ``seg`` to ``seg + 1``, pose
    0 the anchor), its place ``k`` (1..substeps) in it and ``s = k / substeps``."""
    seg = j // substeps
    k = j - seg * substeps + 1
    return seg, k, k / substeps

@njit(**_OPT)
def sample_reference(actions, R0, p0, substeps):
    """The reference the env builds from actions ``(B, H, 10)`` relative to the tcp pose
    ``(R0, p0)`` (arm base frame): the waypoints composed onto the pose (``rot6d_to_mat``) and
    sampled at the control rate (linear in position, slerp ``R_i exp(s log(R_i^T R_i+1))`` in
    rotation, the waypoint itself at ``s = 1``). Returns the knots ``p_fine (B, T, 3)``,
    ``R_fine (B, T, 3, 3)`` and what the pull-back reads: the poses ``P (B, H+1, 3)``,
    ``RW (B, H+1, 3, 3)`` (the anchor, then the waypoints), each waypoint's rot6d columns,
    raw second column and norms, and each segment's log ``phi`` and relative rotation ``Ds``."""
    B, H = actions.shape[0], actions.shape[1]
    T = H * substeps
    P, RW = np.empty((B, H + 1, 3)), np.empty((B, H + 1, 3, 3))
    cols, dd, nss = np.empty((B, H, 3, 3)), np.empty((B, H, 3)), np.empty((B, H, 2))
    phi, Ds = np.empty((B, H, 3)), np.empty((B, H, 3, 3))
    c0, c1, c2, d, ns = np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.empty(2)
    E = np.empty((3, 3))
    for b in range(B):
        P[b, 0] = p0
        RW[b, 0] = R0
        for h in range(H):
            a = actions[b, h]
            rot6d_columns(a[3:9], NORM_FLOOR, c0, c1, c2, d, ns)
            for i in range(3):
                cols[b, h, i, 0], cols[b, h, i, 1], cols[b, h, i, 2] = c0[i], c1[i], c2[i]
                dd[b, h, i] = d[i]
            nss[b, h] = ns
            for i in range(3):
                P[b, h + 1, i] = R0[i, 0] * a[0] + R0[i, 1] * a[1] + R0[i, 2] * a[2] + p0[i]
                for j in range(3):
                    RW[b, h + 1, i, j] = (R0[i, 0] * cols[b, h, 0, j] + R0[i, 1] * cols[b, h, 1, j]
                                          + R0[i, 2] * cols[b, h, 2, j])
        for h in range(H):
            D = Ds[b, h]
            for i in range(3):
                for j in range(3):
                    D[i, j] = RW[b, h, 0, i] * RW[b, h + 1, 0, j] + RW[b, h, 1, i] * RW[b, h + 1, 1, j] \
                        + RW[b, h, 2, i] * RW[b, h + 1, 2, j]
            log_into(D, phi[b, h])
    p_fine, R_fine = np.empty((B, T, 3)), np.empty((B, T, 3, 3))
    for j in range(T):
        seg, k, s = _knot(j, substeps)
        for b in range(B):
            for i in range(3):
                p_fine[b, j, i] = (1.0 - s) * P[b, seg, i] + s * P[b, seg + 1, i]
            if k == substeps:
                R_fine[b, j] = RW[b, seg + 1]
            else:
                exp_into(s * phi[b, seg, 0], s * phi[b, seg, 1], s * phi[b, seg, 2], E)
                for i in range(3):
                    for m in range(3):
                        R_fine[b, j, i, m] = (RW[b, seg, i, 0] * E[0, m] + RW[b, seg, i, 1] * E[1, m]
                                              + RW[b, seg, i, 2] * E[2, m])
    return p_fine, R_fine, P, RW, cols, dd, nss, phi, Ds


@njit(**_OPT)
def waypoint_cost(xs, R_next, P, RW, substeps, w_rot, cost, knots):
    """``sum_h |x_h - p_ref_h|^2 + w_rot |e_R(R_h, R_ref_h)|^2`` at the waypoints of a rollout
    (tcp positions ``xs (B, T, 3)``, rotations ``R_next (T, B, 3, 3)``, as the rollout tapes
    them) against the waypoints ``(P, RW)`` of :func:`sample_reference`. Writes ``cost (B,)``
    and its terms per waypoint ``knots (B, H)`` (the cost is their sum, accumulated in order);
    returns the cotangents of the prediction ``(x_bar (B, T, 3), R_bar (B, T, 3, 3))`` and of the
    waypoints ``(P_bar (B, H+1, 3), Om (B, H+1, 3))`` (rotations as body-frame vectors)."""
    B, T = xs.shape[0], xs.shape[1]
    H = T // substeps
    x_bar, R_bar = np.zeros((B, T, 3)), np.zeros((B, T, 3, 3))
    P_bar, Om = np.zeros((B, H + 1, 3)), np.zeros((B, H + 1, 3))
    M, Mb, G = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
    e, eb = np.empty(3), np.empty(3)
    for b in range(B):
        c = 0.0
        for h in range(H):
            t = h * substeps + substeps - 1
            Rr, Rp = RW[b, h + 1], R_next[t, b]
            ch = 0.0
            for i in range(3):
                dx = xs[b, t, i] - P[b, h + 1, i]
                c += dx * dx
                ch += dx * dx
                x_bar[b, t, i] = 2.0 * dx
                P_bar[b, h + 1, i] -= 2.0 * dx
            for i in range(3):  # M = R_ref^T R
                for j in range(3):
                    M[i, j] = Rr[0, i] * Rp[0, j] + Rr[1, i] * Rp[1, j] + Rr[2, i] * Rp[2, j]
            e[0] = 0.5 * (M[2, 1] - M[1, 2])
            e[1] = 0.5 * (M[0, 2] - M[2, 0])
            e[2] = 0.5 * (M[1, 0] - M[0, 1])
            c += w_rot * (e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
            knots[b, h] = ch + w_rot * (e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
            for i in range(3):
                eb[i] = 2.0 * w_rot * e[i]
            skew_into(eb, Mb)
            for i in range(3):
                for j in range(3):
                    Mb[i, j] *= 0.5
            for i in range(3):  # R_bar = R_ref Mb; R_ref_bar = R Mb^T
                for j in range(3):
                    R_bar[b, t, i, j] = Rr[i, 0] * Mb[0, j] + Rr[i, 1] * Mb[1, j] + Rr[i, 2] * Mb[2, j]
                    G[i, j] = Rp[i, 0] * Mb[j, 0] + Rp[i, 1] * Mb[j, 1] + Rp[i, 2] * Mb[j, 2]
            _body_cotangent(Rr, G, Om[b, h + 1])
        cost[b] = c
    return x_bar, R_bar, P_bar, Om


@njit(**_OPT)
def reference_vjp(pf_bar, Rf_bar, R_fine, phi, Ds, substeps, P_bar, Om):
    """Adds to the waypoints' cotangents ``P_bar``, ``Om`` those of the sampled knots
    (``pf_bar (B, T, 3)``, ``Rf_bar (B, T, 3, 3)``, matrix cotangents), through
    :func:`sample_reference`'s interpolation. The pull-back through slerp is taken in body
    coordinates (perturbations ``R exp([w]x)``): with ``phi = log(R_i^T R_i+1)`` and
    ``E = exp(s phi)``, a knot's cotangent ``w`` gives ``u = s J_l^-1(phi) J_l(s phi) w`` to
    ``R_i+1`` and ``E w - R_i^T R_i+1 u`` to ``R_i``."""
    B, T = pf_bar.shape[0], pf_bar.shape[1]
    E, Jl, Jli = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
    w, w1, u, sp = np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    for j in range(T):
        seg, k, s = _knot(j, substeps)
        for b in range(B):
            for i in range(3):
                P_bar[b, seg, i] += (1.0 - s) * pf_bar[b, j, i]
                P_bar[b, seg + 1, i] += s * pf_bar[b, j, i]
            w[:] = 0.0
            _body_cotangent(R_fine[b, j], Rf_bar[b, j], w)
            if k == substeps:
                for i in range(3):
                    Om[b, seg + 1, i] += w[i]
                continue
            for i in range(3):
                sp[i] = s * phi[b, seg, i]
            exp_into(sp[0], sp[1], sp[2], E)
            left_jacobian(sp, Jl)
            left_jacobian_inverse(phi[b, seg], Jli)
            for i in range(3):
                w1[i] = Jl[i, 0] * w[0] + Jl[i, 1] * w[1] + Jl[i, 2] * w[2]
            for i in range(3):
                u[i] = s * (Jli[i, 0] * w1[0] + Jli[i, 1] * w1[1] + Jli[i, 2] * w1[2])
            D = Ds[b, seg]
            for i in range(3):
                Om[b, seg + 1, i] += u[i]
                Om[b, seg, i] += (E[i, 0] * w[0] + E[i, 1] * w[1] + E[i, 2] * w[2]
                                  - (D[i, 0] * u[0] + D[i, 1] * u[1] + D[i, 2] * u[2]))


@njit(**_OPT)
def actions_vjp(actions, R0, cols, dd, nss, P_bar, Om, a_bar):
    """The actions' cotangent ``a_bar (B, H, 10)`` (zero in the width) from the waypoints'
    (``P_bar``, ``Om`` of :func:`waypoint_cost` and :func:`reference_vjp`): ``p_ref = R0 p_rel +
    p0``; ``R_ref = R0 R_rel`` (a body perturbation of ``R_rel`` is ``R_ref``'s); ``R_rel``'s
    matrix cotangent ``0.5 R_rel [Om]x``, through ``rot6d_to_mat``. Every rotation is one
    (``rot6d_to_mat``'s image), so only the tangent part of a cotangent reaches the actions:
    this is the gradient torch's autograd gives through ``slerp_t``, to rounding."""
    B, H = actions.shape[0], actions.shape[1]
    a_bar[:] = 0.0
    Sx, Rb = np.empty((3, 3)), np.empty((3, 3))
    c0, c1, c2 = np.empty(3), np.empty(3), np.empty(3)
    c0b, c1b, c2b, db, tmp = np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    for b in range(B):
        for h in range(H):
            for i in range(3):
                a_bar[b, h, i] = R0[0, i] * P_bar[b, h + 1, 0] + R0[1, i] * P_bar[b, h + 1, 1] \
                    + R0[2, i] * P_bar[b, h + 1, 2]
            skew_into(Om[b, h + 1], Sx)
            C = cols[b, h]
            for i in range(3):
                for j in range(3):
                    Rb[i, j] = 0.5 * (C[i, 0] * Sx[0, j] + C[i, 1] * Sx[1, j] + C[i, 2] * Sx[2, j])
                c0[i], c1[i], c2[i] = C[i, 0], C[i, 1], C[i, 2]
            rot6d_columns_vjp(actions[b, h, 3:9], NORM_FLOOR, c0, c1, c2, dd[b, h], nss[b, h], Rb, a_bar[b, h, 3:9], c0b, c1b, c2b, db,
                              tmp)
