"""Compiled inner loops of the velocity-limited IK rollout and its adjoint (numba).

The IK-QP has 6 variables and the tracking cost rolls it for 16 steps over a batch of 32;
written as batched numpy, every step was a few hundred array operations on arrays of a few
hundred numbers, and the interpreter overhead of those operations (not their arithmetic) set
the time. Here one call does one rollout step for the whole batch (the QP's data, its exact
solution) and one call does the whole backward pass. The mathematics is documented in
``embodiments/ik.py``; this file only executes it. Pinocchio still evaluates every
configuration's pose and Jacobian (``PinocchioArm.fk_jacobian``), between the step calls.

Everything is float64 without fast-math, so the results equal the numpy formulation to
rounding (tests compare the two and hold the gradient to finite differences).
"""
from __future__ import annotations

import numpy as np
from numba import njit

LOWER, FREE, UPPER = -1, 0, 1
_OPT = dict(cache=True, nogil=True)


# ---------------------------------------------------------------------- small linear algebra
@njit(**_OPT)
def _solve_free(H, rhs, free, out):
    """``out_F = H_FF^-1 rhs_F`` and ``out = 0`` elsewhere, by Cholesky; False if ``H_FF`` is
    not positive definite."""
    n = H.shape[0]
    idx = np.empty(n, np.int64)
    m = 0
    for i in range(n):
        out[i] = 0.0
        if free[i]:
            idx[m] = i
            m += 1
    L = np.zeros((m, m))
    for i in range(m):
        for j in range(i + 1):
            s = H[idx[i], idx[j]]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                if s <= 0.0:
                    return False
                L[i, i] = np.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
    y = np.empty(m)
    for i in range(m):
        s = rhs[idx[i]]
        for k in range(i):
            s -= L[i, k] * y[k]
        y[i] = s / L[i, i]
    for i in range(m - 1, -1, -1):
        s = y[i]
        for k in range(i + 1, m):
            s -= L[k, i] * y[k]
        y[i] = s / L[i, i]
        out[idx[i]] = y[i]
    return True


@njit(**_OPT)
def so3_log(M, out):
    """``log(M)`` of one rotation, robust up to an angle of pi."""
    v0 = 0.5 * (M[2, 1] - M[1, 2])
    v1 = 0.5 * (M[0, 2] - M[2, 0])
    v2 = 0.5 * (M[1, 0] - M[0, 1])
    c = 0.5 * (M[0, 0] + M[1, 1] + M[2, 2] - 1.0)
    c = min(1.0, max(-1.0, c))
    s = np.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    if c > -0.7:  # angle below ~134 degrees: the skew part determines the axis well
        if s < 1e-6:
            r = 1.0 + s * s / 6.0
        else:
            r = np.arctan2(s, c) / s
        out[0], out[1], out[2] = v0 * r, v1 * r, v2 * r
        return
    # near pi: the axis from the symmetric part, (M + M^T) / 2 - c I = (1 - c) n n^T
    best, k = -1.0, 0
    for i in range(3):
        d = M[i, i] - c
        if d > best:
            best, k = d, i
    n = np.empty(3)
    for i in range(3):
        n[i] = 0.5 * (M[i, k] + M[k, i]) - (c if i == k else 0.0)
    nn = np.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
    if n[0] * v0 + n[1] * v1 + n[2] * v2 < 0.0:
        nn = -nn
    th = np.arctan2(s, c)
    for i in range(3):
        out[i] = th * n[i] / nn


@njit(**_OPT)
def _skew(w, out):
    """``out = [w]x``."""
    out[0, 0] = out[1, 1] = out[2, 2] = 0.0
    out[0, 1], out[0, 2], out[1, 2] = -w[2], w[1], -w[0]
    out[1, 0], out[2, 0], out[2, 1] = w[2], -w[1], w[0]


@njit(**_OPT)
def _left_jacobian_inverse(phi, out):
    """``J_l^-1(phi)``: ``exp([eta]) exp([phi]) = exp([phi + J_l^-1 eta])`` to first order."""
    th2 = phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2]
    if th2 < 1e-8:
        coef = 1.0 / 12.0 + th2 / 720.0
    else:
        th = np.sqrt(th2)
        coef = 1.0 / th2 - (1.0 + np.cos(th)) / (2.0 * th * np.sin(th))
    S = np.empty((3, 3))
    _skew(phi, S)
    for i in range(3):
        for j in range(3):
            ss = 0.0
            for k in range(3):
                ss += S[i, k] * S[k, j]
            out[i, j] = (1.0 if i == j else 0.0) - 0.5 * S[i, j] + coef * ss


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


# ---------------------------------------------------------------------- the box QP
@njit(**_OPT)
def box_qp(H, g, lo, hi, active, x, tol=1e-12, pdas_iter=3):
    """Exact minimiser of ``0.5 x^T H x + g^T x`` on ``lo <= x <= hi`` from the active-set
    guess ``active`` (updated in place; the solution goes to ``x``): primal-dual active-set
    steps, then single most-violated corrections (see ``box_qp.polish``). Returns True when
    the KKT conditions hold."""
    n = H.shape[0]
    free = np.empty(n, np.bool_)
    rhs = np.empty(n)
    xf = np.empty(n)
    for it in range(4 * n + pdas_iter + 1):
        for i in range(n):
            free[i] = active[i] == FREE
            x[i] = lo[i] if active[i] == LOWER else (hi[i] if active[i] == UPPER else 0.0)
        for i in range(n):
            s = -g[i]
            for j in range(n):
                s -= H[i, j] * x[j]
            rhs[i] = s
        if not _solve_free(H, rhs, free, xf):
            return False
        for i in range(n):
            if free[i]:
                x[i] = xf[i]
        # violations: a free variable out of its box, an active one with a wrong-sign multiplier
        worst, worst_i, worst_to = 0.0, -1, FREE
        changed = False
        last = it == 4 * n + pdas_iter
        for i in range(n):
            r = g[i]
            for j in range(n):
                r += H[i, j] * x[j]
            viol, to = 0.0, FREE
            if free[i]:
                if x[i] < lo[i] - tol:
                    viol, to = lo[i] - x[i], LOWER
                elif x[i] > hi[i] + tol:
                    viol, to = x[i] - hi[i], UPPER
            elif active[i] == LOWER and r < -tol:
                viol, to = -r, FREE
            elif active[i] == UPPER and r > tol:
                viol, to = r, FREE
            if viol > 0.0:
                if last:
                    return False
                if it < pdas_iter:
                    active[i] = to
                    changed = True
                elif viol > worst:
                    worst, worst_i, worst_to = viol, i, to
        if it >= pdas_iter and worst_i >= 0:
            active[worst_i] = worst_to
            changed = True
        if not changed:
            return True
    return False


@njit(**_OPT)
def box_qp_vjp(H, active, x_bar, g_bar, b_bar):
    """Cotangents of ``g`` and of the active bounds from that of the solution (see
    ``BoxQPSolution.vjp``)."""
    n = H.shape[0]
    free = np.empty(n, np.bool_)
    for i in range(n):
        free[i] = active[i] == FREE
    y = np.empty(n)
    _solve_free(H, x_bar, free, y)
    for i in range(n):
        g_bar[i] = -y[i]
        if free[i]:
            b_bar[i] = 0.0
        else:
            s = x_bar[i]
            for j in range(n):
                s -= H[i, j] * y[j]
            b_bar[i] = s


# ---------------------------------------------------------------------- one rollout step
# which bound of the box is in force for a variable: a constant (the speed limit), the joint
# limit (it moves with q) or the acceleration limit (it moves with the previous step)
BOUND_SPEED, BOUND_JOINT, BOUND_ACCEL = 0, 1, 2


@njit(**_OPT)
def qp_terms(q, dq_prev, x, R, J, p_ref, R_ref, W, reg, mu, q_posture, vel, acc, lower, upper,
             H, g, lo, hi, e, phi, kind_lo, kind_hi):
    """The IK-QP of every batch row (outputs in the trailing arrays, batch first).

    The box of each joint is the tightest of the speed limit ``+-vel``, the acceleration
    limit ``dq_prev +- acc`` and the joint limits; ``kind_lo``/``kind_hi`` say which is in
    force (``BOUND_*``)."""
    B, n = q.shape
    M = np.empty((3, 3))
    ph = np.empty(3)
    for b in range(B):
        for i in range(3):
            for j in range(3):
                s = 0.0
                for k in range(3):
                    s += R_ref[b, i, k] * R[b, j, k]
                M[i, j] = s
        so3_log(M, ph)
        for i in range(3):
            phi[b, i] = ph[i]
            e[b, i] = p_ref[b, i] - x[b, i]
            e[b, 3 + i] = ph[i]
        for i in range(n):
            for j in range(i, n):
                s = 0.0
                for r in range(6):
                    s += J[b, r, i] * W[r] * J[b, r, j]
                H[b, i, j] = s
                H[b, j, i] = s
            H[b, i, i] += reg
            s = 0.0
            for r in range(6):
                s += J[b, r, i] * W[r] * e[b, r]
            g[b, i] = -s - mu * (q_posture[i] - q[b, i])
            h_, kh = vel[i], BOUND_SPEED
            l_, kl = -vel[i], BOUND_SPEED
            a_hi, a_lo = dq_prev[b, i] + acc[i], dq_prev[b, i] - acc[i]
            if a_hi < h_:
                h_, kh = a_hi, BOUND_ACCEL
            if a_lo > l_:
                l_, kl = a_lo, BOUND_ACCEL
            j_hi, j_lo = upper[i] - q[b, i], lower[i] - q[b, i]
            if j_hi < h_:  # the joint limits win over the rate limits
                h_, kh = j_hi, BOUND_JOINT
            if j_lo > l_:
                l_, kl = j_lo, BOUND_JOINT
            if l_ > h_:
                # infeasible box (a configuration outside its limits, or one the rate limits
                # carry past a joint limit): the joint limit holds, the other bound yields
                if kh == BOUND_JOINT:
                    l_, kl = h_, kh
                else:
                    h_, kh = l_, kl
            hi[b, i], kind_hi[b, i] = h_, kh
            lo[b, i], kind_lo[b, i] = l_, kl


@njit(**_OPT)
def guess_from_solution(x, lo, hi, tol, active):
    """Active-set guess from an approximate solution (ProxSuite's): within ``tol`` of a
    bound counts as at it."""
    B, n = x.shape
    for b in range(B):
        for i in range(n):
            active[b, i] = LOWER if x[b, i] <= lo[b, i] + tol else (UPPER if x[b, i] >= hi[b, i] - tol else FREE)


@njit(**_OPT)
def solve_batch(H, g, lo, hi, active, use_guess, x, ok):
    """Exact box-QP solutions of a batch; ``active`` is the guess (when ``use_guess``; else
    it is made from the clipped unconstrained minimiser) and comes back as the solution's."""
    B, n = g.shape
    xu = np.empty(n)
    allfree = np.ones(n, np.bool_)
    for b in range(B):
        if not use_guess:
            rhs = -g[b]
            if _solve_free(H[b], rhs, allfree, xu):
                for i in range(n):
                    active[b, i] = LOWER if xu[i] < lo[b, i] else (UPPER if xu[i] > hi[b, i] else FREE)
            else:
                active[b, :] = FREE
        ok[b] = box_qp(H[b], g[b], lo[b], hi[b], active[b], x[b])
        for i in range(n):  # a failed polish still returns a feasible point
            x[b, i] = min(hi[b, i], max(lo[b, i], x[b, i]))


# ---------------------------------------------------------------------- the adjoint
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
            box_qp_vjp(H_t[t, b], active[t, b], x_sol, g_bar, b_bar)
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
            _left_jacobian_inverse(phi[t, b], Jl)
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
            _skew(eta, Sx)
            for i in range(3):
                for j in range(3):
                    s = 0.0
                    for k in range(3):
                        s += Sx[i, k] * R_ref[t, b, k, j]
                    Rr_bar[b, t, i, j] = 0.5 * s
            q_bar[:] = qb
            d_bar[:] = d_next
