"""The compiled SO(3) helpers of the controllers' inner loops (numba), one rotation at a time.

``ur10e.ik_kernels`` and ``ur10e.cost_kernels`` (the UR10e's IK rollout and its adjoint) and
``uam.model_kernels`` (the UAM's RK4 model) call these from their own compiled loops, where a numpy call per rotation would cost
more than the arithmetic. Everything else (batched, numpy or torch) is
``umiable_bench.geometry``, whose conventions these follow (rotation vectors are axis *
angle, ``skew(w) @ v = w x v``); the tests hold the two to each other.

float64 without fast-math.
"""
from __future__ import annotations

import numpy as np
from numba import njit

_OPT = dict(cache=True, nogil=True)
_TINY_SQ = 1e-24  # geometry._TINY squared: rot6d_to_mat_t's normalisation floor


@njit(**_OPT)
def so3_log(M, out):
    """``out = log(M)`` of one rotation ``M (3, 3)``, robust up to an angle of pi."""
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
def so3_exp(w0, w1, w2, out):
    """``out = exp([w]x)`` of the rotation vector ``(w0, w1, w2)`` (Rodrigues' formula, a
    series near zero)."""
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
def skew(w, out):
    """``out = [w]x``."""
    out[0, 0] = out[1, 1] = out[2, 2] = 0.0
    out[0, 1], out[0, 2], out[1, 2] = -w[2], w[1], -w[0]
    out[1, 0], out[2, 0], out[2, 1] = w[2], -w[1], w[0]


@njit(**_OPT)
def _eye_plus(phi, a, b, out):
    """``out = I + a [phi]x + b [phi]x^2``, the form of both SO(3) Jacobians."""
    S = np.empty((3, 3))
    skew(phi, S)
    for i in range(3):
        for j in range(3):
            ss = 0.0
            for k in range(3):
                ss += S[i, k] * S[k, j]
            out[i, j] = (1.0 if i == j else 0.0) + a * S[i, j] + b * ss


@njit(**_OPT)
def compose(R1, p1, R2, p2, R, p):
    """The frame ``(R2, p2)`` given in the frame ``(R1, p1)``, in the latter's parent:
    ``R = R1 R2``, ``p = p1 + R1 p2`` (``R``, ``p`` must not alias the inputs)."""
    for i in range(3):
        acc = p1[i]
        for k in range(3):
            acc += R1[i, k] * p2[k]
        p[i] = acc
        for j in range(3):
            acc = 0.0
            for k in range(3):
                acc += R1[i, k] * R2[k, j]
            R[i, j] = acc


@njit(**_OPT)
def left_jacobian_inverse(phi, out):
    """``J_l^-1(phi)``: ``exp([eta]) exp([phi]) = exp([phi + J_l^-1 eta])`` to first order."""
    th2 = phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2]
    if th2 < 1e-8:
        coef = 1.0 / 12.0 + th2 / 720.0
    else:
        th = np.sqrt(th2)
        coef = 1.0 / th2 - (1.0 + np.cos(th)) / (2.0 * th * np.sin(th))
    _eye_plus(phi, -0.5, coef, out)


@njit(**_OPT)
def left_jacobian(phi, out):
    """``J_l(phi)``: ``exp([phi + d]) = exp([J_l d]) exp([phi])`` to first order (the inverse of
    :func:`left_jacobian_inverse`); ``J_l(phi)^T`` is the right Jacobian."""
    th2 = phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2]
    if th2 < 1e-8:
        b, c = 0.5 - th2 / 24.0, 1.0 / 6.0 - th2 / 120.0
    else:
        th = np.sqrt(th2)
        b, c = (1.0 - np.cos(th)) / th2, (th - np.sin(th)) / (th2 * th)
    _eye_plus(phi, b, c, out)


@njit(**_OPT)
def div_norm_vjp(v, n_eff, passes, u_bar, out):
    """The vector-Jacobian product of ``u = v / n_eff`` with ``n_eff = max(|v|, floor)`` (or
    ``sqrt(max(|v|^2, floor^2))``): ``(u_bar - v (v . u_bar) / n_eff^2) / n_eff`` where the
    norm passes its gradient (``passes``: ``|v| >= floor``, as torch's ``clamp_min``), else
    ``u_bar / n_eff`` (the floor is a constant)."""
    if passes:
        d = (v[0] * u_bar[0] + v[1] * u_bar[1] + v[2] * u_bar[2]) / (n_eff * n_eff)
        for i in range(3):
            out[i] = (u_bar[i] - v[i] * d) / n_eff
    else:
        for i in range(3):
            out[i] = u_bar[i] / n_eff


@njit(**_OPT)
def rot6d_columns(a, c0, c1, c2, d, ns):
    """``geometry.rot6d_to_mat_t`` of one waypoint's ``a[3:9]``: the columns ``c0, c1, c2``,
    the projected second column ``d`` and ``ns = (|a0|^2, n0, |d|^2, n1)``."""
    s0 = a[3] * a[3] + a[4] * a[4] + a[5] * a[5]
    n0 = np.sqrt(max(s0, _TINY_SQ))
    for i in range(3):
        c0[i] = a[3 + i] / n0
    dot = c0[0] * a[6] + c0[1] * a[7] + c0[2] * a[8]
    for i in range(3):
        d[i] = a[6 + i] - dot * c0[i]
    s1 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    n1 = np.sqrt(max(s1, _TINY_SQ))
    for i in range(3):
        c1[i] = d[i] / n1
    c2[0] = c0[1] * c1[2] - c0[2] * c1[1]
    c2[1] = c0[2] * c1[0] - c0[0] * c1[2]
    c2[2] = c0[0] * c1[1] - c0[1] * c1[0]
    ns[0], ns[1], ns[2], ns[3] = s0, n0, s1, n1

@njit(**_OPT)
def rot6d_columns_vjp(a, c0, c1, c2, d, ns, Rb, a_bar, c0b, c1b, c2b, db, tmp):
    """Pull the rotation's cotangent ``Rb (3, 3)`` back through :func:`rot6d_columns` (whose
    outputs ``c0, c1, c2, d, ns`` for ``a`` are given), adding to ``a_bar[3:9]``: the chain rule
    of torch's autograd through ``rot6d_to_mat_t``. ``c0b ... tmp``: scratch (3,)."""
    for i in range(3):
        c0b[i], c1b[i], c2b[i] = Rb[i, 0], Rb[i, 1], Rb[i, 2]
    # c2 = c0 x c1
    c0b[0] += c1[1] * c2b[2] - c1[2] * c2b[1]
    c0b[1] += c1[2] * c2b[0] - c1[0] * c2b[2]
    c0b[2] += c1[0] * c2b[1] - c1[1] * c2b[0]
    c1b[0] += c2b[1] * c0[2] - c2b[2] * c0[1]
    c1b[1] += c2b[2] * c0[0] - c2b[0] * c0[2]
    c1b[2] += c2b[0] * c0[1] - c2b[1] * c0[0]
    div_norm_vjp(d, ns[3], ns[2] >= _TINY_SQ, c1b, db)
    dot = c0[0] * a[6] + c0[1] * a[7] + c0[2] * a[8]
    cdb = c0[0] * db[0] + c0[1] * db[1] + c0[2] * db[2]
    for i in range(3):  # d = a[6:9] - (c0 . a[6:9]) c0
        a_bar[6 + i] += db[i] - c0[i] * cdb
        c0b[i] -= dot * db[i] + a[6 + i] * cdb
    div_norm_vjp(a[3:6], ns[1], ns[0] >= _TINY_SQ, c0b, tmp)
    for i in range(3):
        a_bar[3 + i] += tmp[i]
