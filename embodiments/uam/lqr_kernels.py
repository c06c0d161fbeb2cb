"""The UAM's 50 Hz MPC QP solved on its stages (Riccati), not condensed (numba).

The tick's QP (``mpc.py``) is a linear-quadratic problem with box-bounded inputs:

    minimise   1/2 sum_(k=1..N) |C x_k + rho_k|^2_W + 1/2 sum_(k=0..N-1) |u_k|^2_D
    subject to x_0 = 0,  x_(k+1) = A x_k + B u_k + c,  lo_k <= u_k <= hi_k

(error state ``x`` 22, input deviation ``u`` 10, N = 16 knots). Condensed, it is a dense
160-variable QP whose Hessian costs ``O(N^2)`` products to build and ``O((N nu)^3)`` to
factor (about 0.2 + 0.45 ms a tick). On its stages one Riccati recursion solves it in
``O(N nx^3)``: with ``Q = C^T W C`` and ``q_k = C^T W rho_k``, from ``P = Q``, ``p = q_N``,

    S = D_F + B_F^T P B_F,   K_k = S^-1 B_F^T P A,   k_k = -S^-1 B_F^T (P c' + p)
    P <- Q + A^T P A - (B_F^T P A)^T K_k,   p <- q_k + A^T (P c' + p) + (B_F^T P A)^T k_k

where ``F`` are stage k's free inputs and ``c' = c + B_A u_A`` carries the inputs held at a
bound. The forward pass gives ``u_k = k_k - K_k x_k`` (free) and the states; the adjoint
``lambda_k = Q x_k + q_k + A^T lambda_(k+1)`` gives the objective's gradient
``D u_k + B^T lambda_(k+1)`` (the condensed ``H u + g``), whose sign on a held input is its
bound's multiplier.

The active set is found as :func:`box_qp.solve_one` finds it on the condensed QP, with the
same rules and tolerance: from a guess (the previous tick's), every violated coordinate
changes at once for ``pdas_iter`` passes, then the most violated one at a time (which cannot
cycle). The answer is the minimiser of the condensed QP to rounding (``tests/test_lqr.py``
holds it to the dense exact solver's) and, as the last pass is on the final active set alone,
the same bits for the same inputs however the set was reached. The two products per stage
that dominate, ``P [A B]`` and ``[A B]^T P [A B]``, are BLAS calls (on one thread:
``box_qp.single_thread_blas``); everything is float64 without fast-math.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from umiable_bench.embodiments.box_qp import FREE, LOWER, UPPER

_OPT = dict(cache=True, nogil=True)
OK, NOT_POSITIVE, NOT_SETTLED = 0, 1, 2


@njit(**_OPT)
def _row_update(K, kff, a, b, f):
    """Row ``a`` of the system ``S [K kff] = rhs`` in a triangular solve: minus ``f`` times row
    ``b``, or (``b < 0``) divided by the pivot ``f``."""
    if b < 0:
        inv = 1.0 / f
        for j in range(K.shape[1]):
            K[a, j] *= inv
        kff[a] *= inv
        return
    for j in range(K.shape[1]):
        K[a, j] -= f * K[b, j]
    kff[a] -= f * kff[b]


@njit(**_OPT)
def _pass(A, AB, ABT, B, c, Q, q, D, lo, hi, active, u, x, grad, K, kff, free_idx, n_free):
    """One Riccati solve on the active set ``active (N, nu)``: the inputs ``u``, states ``x
    (N + 1, nx)`` and the objective's gradient ``grad (N, nu)``; False if a stage's ``S`` is
    not positive definite (or not finite)."""
    N, nu = u.shape
    nx = A.shape[0]
    m = nx + nu
    P = Q.copy()
    p = q[N].copy()
    PAB = np.empty((nx, m))
    Z = np.empty((m, m))
    cp = np.empty(nx)
    t = np.empty(nx)
    L = np.empty((nu, nu))
    Pn = np.empty((nx, nx))
    for k in range(N - 1, -1, -1):
        nf = 0
        for i in range(nu):
            if active[k, i] == FREE:
                free_idx[k, nf] = i
                nf += 1
        n_free[k] = nf
        # c' = c + B_A u_A: the held inputs' push; t = P c' + p
        for r in range(nx):
            cp[r] = c[r]
        for i in range(nu):
            a = active[k, i]
            if a != FREE:
                v = lo[k, i] if a == LOWER else hi[k, i]
                for r in range(nx):
                    cp[r] += B[r, i] * v
        for r in range(nx):
            acc = p[r]
            for j in range(nx):
                acc += P[r, j] * cp[j]
            t[r] = acc
        np.dot(P, AB, PAB)    # P [A B]
        np.dot(ABT, PAB, Z)   # [A B]^T P [A B]: A^T P A, B^T P A, B^T P B
        # S = D_F + B_F^T P B_F (Cholesky), K = S^-1 B_F^T P A, kff = -S^-1 B_F^T t
        for a in range(nf):
            ia = free_idx[k, a]
            for b in range(a + 1):
                s = Z[nx + ia, nx + free_idx[k, b]]
                if a == b:
                    s += D[ia]
                for j in range(b):
                    s -= L[a, j] * L[b, j]
                if a == b:
                    if not s > 0.0:  # also NaN
                        return False
                    L[a, a] = np.sqrt(s)
                else:
                    L[a, b] = s / L[b, b]
        for a in range(nf):
            ia = free_idx[k, a]
            acc = 0.0
            for r in range(nx):
                acc += B[r, ia] * t[r]
            kff[k, a] = -acc
            for j in range(nx):
                K[k, a, j] = Z[nx + ia, j]
        for a in range(nf):  # forward substitution, row by row (rows of K are contiguous)
            for b in range(a):
                _row_update(K[k], kff[k], a, b, L[a, b])
            _row_update(K[k], kff[k], a, -1, L[a, a])
        for a in range(nf - 1, -1, -1):  # back substitution
            for b in range(a + 1, nf):
                _row_update(K[k], kff[k], a, b, L[b, a])
            _row_update(K[k], kff[k], a, -1, L[a, a])
        if k == 0:
            break
        # P <- Q + A^T P A - Y^T K (symmetrised), p <- q_k + A^T t + Y^T kff, Y = B_F^T P A
        for i in range(nx):
            for j in range(nx):
                Pn[i, j] = Z[i, j]
        for a in range(nf):
            ia = free_idx[k, a]
            for i in range(nx):
                y = Z[nx + ia, i]
                for j in range(nx):
                    Pn[i, j] -= y * K[k, a, j]
        for i in range(nx):
            for j in range(i + 1):
                v = Q[i, j] + 0.5 * (Pn[i, j] + Pn[j, i])
                P[i, j] = v
                P[j, i] = v
        for i in range(nx):
            acc = q[k, i]
            for r in range(nx):
                acc += A[r, i] * t[r]
            for a in range(nf):
                acc += Z[nx + free_idx[k, a], i] * kff[k, a]
            p[i] = acc
    # forward: the inputs and states
    for r in range(nx):
        x[0, r] = 0.0
    for k in range(N):
        for i in range(nu):
            a = active[k, i]
            if a != FREE:
                u[k, i] = lo[k, i] if a == LOWER else hi[k, i]
        for a in range(n_free[k]):
            acc = kff[k, a]
            for j in range(nx):
                acc -= K[k, a, j] * x[k, j]
            u[k, free_idx[k, a]] = acc
        for r in range(nx):
            acc = c[r]
            for j in range(nx):
                acc += A[r, j] * x[k, j]
            for i in range(nu):
                acc += B[r, i] * u[k, i]
            x[k + 1, r] = acc
    # adjoint: lambda_N = Q x_N + q_N, grad_(k-1) = D u_(k-1) + B^T lambda_k,
    # lambda_k = Q x_k + q_k + A^T lambda_(k+1)
    lam = np.empty(nx)
    nxt = np.empty(nx)
    for r in range(nx):
        acc = q[N, r]
        for j in range(nx):
            acc += Q[r, j] * x[N, j]
        lam[r] = acc
    for k in range(N, 0, -1):
        for i in range(nu):
            acc = D[i] * u[k - 1, i]
            for r in range(nx):
                acc += B[r, i] * lam[r]
            grad[k - 1, i] = acc
        if k == 1:
            break
        for r in range(nx):
            acc = q[k - 1, r]
            for j in range(nx):
                acc += Q[r, j] * x[k - 1, j]
            for j in range(nx):
                acc += A[j, r] * lam[j]
            nxt[r] = acc
        lam[:] = nxt
    return True


@njit(**_OPT)
def _scratch(A, B, N):
    """:func:`_pass`'s inputs ``[A B]`` and its transpose, and its outputs' buffers."""
    nx, nu = B.shape
    AB = np.empty((nx, nx + nu))
    for r in range(nx):
        for j in range(nx):
            AB[r, j] = A[r, j]
        for j in range(nu):
            AB[r, nx + j] = B[r, j]
    ABT = np.ascontiguousarray(AB.T)
    return (AB, ABT, np.empty((N + 1, nx)), np.empty((N, nu)), np.empty((N, nu, nx)), np.empty((N, nu)),
            np.empty((N, nu), np.int64), np.empty(N, np.int64))


@njit(**_OPT)
def first_gain(A, B, Q, D, N, K0):
    """The first stage's feedback gain ``K0 (nu, nx)`` of the LQ problem above with every
    input free (``u_0 = k_0 - K0 x_0``): how the receding-horizon controller, which applies
    its first input and solves again, answers a state error. False where a stage's system is
    not positive definite."""
    nx, nu = B.shape
    AB, ABT, x, grad, K, kff, free_idx, n_free = _scratch(A, B, N)
    active = np.full((N, nu), FREE, np.int64)
    lo, hi = np.full((N, nu), -np.inf), np.full((N, nu), np.inf)
    if not _pass(A, AB, ABT, B, np.zeros(nx), Q, np.zeros((N + 1, nx)), D, lo, hi, active, np.empty((N, nu)), x,
                 grad, K, kff, free_idx, n_free):
        return False
    K0[:] = K[0]
    return True


@njit(**_OPT)
def box_lqr(A, B, c, Q, q, D, lo, hi, active, u, tol=1e-12, pdas_iter=8):
    """The minimiser ``u (N, nu)`` of the box-bounded LQ problem above from the active-set
    guess ``active (N, nu)`` (LOWER / FREE / UPPER; updated in place). ``q (N + 1, nx)``: row
    k is knot k's linear term (row 0 is not read); ``lo, hi (N, nu)``. Returns ``OK`` when the
    KKT conditions hold to ``tol``, ``NOT_POSITIVE`` if a stage's system is not positive
    definite or not finite, ``NOT_SETTLED`` if the active set did not settle."""
    N, nu = u.shape
    n = N * nu
    AB, ABT, x, grad, K, kff, free_idx, n_free = _scratch(A, B, N)
    for it in range(4 * n + pdas_iter + 1):
        if not _pass(A, AB, ABT, B, c, Q, q, D, lo, hi, active, u, x, grad, K, kff, free_idx, n_free):
            return NOT_POSITIVE
        for k in range(N):
            for i in range(nu):
                if not np.isfinite(u[k, i]) or not np.isfinite(grad[k, i]):
                    return NOT_POSITIVE
        # the rules of box_qp.solve_one: a free input out of its box joins the active set,
        # a held one whose multiplier has the wrong sign leaves it
        worst, worst_k, worst_i, worst_to = 0.0, -1, -1, FREE
        changed = False
        last = it == 4 * n + pdas_iter
        for k in range(N):
            for i in range(nu):
                a = active[k, i]
                viol, to = 0.0, FREE
                if a == FREE:
                    if u[k, i] < lo[k, i] - tol:
                        viol, to = lo[k, i] - u[k, i], LOWER
                    elif u[k, i] > hi[k, i] + tol:
                        viol, to = u[k, i] - hi[k, i], UPPER
                elif a == LOWER and grad[k, i] < -tol:
                    viol, to = -grad[k, i], FREE
                elif a == UPPER and grad[k, i] > tol:
                    viol, to = grad[k, i], FREE
                if viol > 0.0:
                    if last:
                        return NOT_SETTLED
                    if it < pdas_iter:
                        active[k, i] = to
                        changed = True
                    elif viol > worst:
                        worst, worst_k, worst_i, worst_to = viol, k, i, to
        if it >= pdas_iter and worst_k >= 0:
            active[worst_k, worst_i] = worst_to
            changed = True
        if not changed:
            for k in range(N):
                for i in range(nu):
                    u[k, i] = min(max(u[k, i], lo[k, i]), hi[k, i])
            return OK
    return NOT_SETTLED
