"""Compiled twins of :func:`umiable_bench.baselines.eadp.env_action` and of its gradient
(numba, float64, no fast-math), for the guidance step of embodiments whose tracking cost has
a numpy gradient (``tracking_cost_grad``): with them a guidance step runs no torch graph
but the normaliser's affine map. :func:`guidance_step` is the step itself (the clip and
``x - scale * grad``), for every embodiment.

:func:`env_action` gives the values of ``eadp.env_action``; :func:`env_action_vjp` the
gradient torch's autograd takes through it, rule for rule: positions clamped to the bound
(gradient where inside it, bounds included), each rot6d normalisation with the value of
``v / max(|v|, 1e-6)`` and the gradient of ``v / max(|v|, floor)``, a degenerate pair (the
env's own test) the identity without gradient, the width clamped and not guided.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from umiable_bench.embodiments.so3_kernels import div_norm_vjp

_OPT = dict(cache=True, nogil=True)


@njit(**_OPT)
def _columns(u, degenerate, c0, c1, d, ns):
    """The two orthonormalised rot6d columns of one waypoint ``u (10,)``, the projected second
    column ``d`` and ``ns = (|u[3:6]|, |d|, c0 . u[6:9], bad)``."""
    n0 = np.sqrt(u[3] * u[3] + u[4] * u[4] + u[5] * u[5])
    m0 = max(n0, degenerate)
    for i in range(3):
        c0[i] = u[3 + i] / m0
    dot = c0[0] * u[6] + c0[1] * u[7] + c0[2] * u[8]
    for i in range(3):
        d[i] = u[6 + i] - dot * c0[i]
    n1 = np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
    m1 = max(n1, degenerate)
    for i in range(3):
        c1[i] = d[i] / m1
    nb = np.sqrt(u[6] * u[6] + u[7] * u[7] + u[8] * u[8])
    x0 = u[4] * u[8] - u[5] * u[7]
    x1 = u[5] * u[6] - u[3] * u[8]
    x2 = u[3] * u[7] - u[4] * u[6]
    sin = np.sqrt(x0 * x0 + x1 * x1 + x2 * x2) / max(n0 * nb, 1e-30)
    finite = True
    for i in range(3, 9):
        finite = finite and np.isfinite(u[i])
    bad = (n0 < 1e-3) or (nb < 1e-3) or (sin < 2e-3) or not finite
    ns[0], ns[1], ns[2], ns[3] = n0, n1, dot, 1.0 if bad else 0.0


@njit(**_OPT)
def env_action(u, bound, max_width, degenerate, out):
    """``eadp.env_action`` of un-normalised candidates ``u (B, H, 10)`` into ``out``."""
    c0, c1, d, ns = np.empty(3), np.empty(3), np.empty(3), np.empty(4)
    for b in range(u.shape[0]):
        for h in range(u.shape[1]):
            w = u[b, h]
            for i in range(3):
                out[b, h, i] = min(bound, max(-bound, w[i]))
            _columns(w, degenerate, c0, c1, d, ns)
            if ns[3] != 0.0:
                for i in range(6):
                    out[b, h, 3 + i] = 0.0
                out[b, h, 3], out[b, h, 7] = 1.0, 1.0
            else:
                for i in range(3):
                    out[b, h, 3 + i], out[b, h, 6 + i] = c0[i], c1[i]
            out[b, h, 9] = min(max_width, max(0.0, w[9]))


@njit(**_OPT)
def env_action_vjp(u, a_bar, bound, degenerate, floor, u_bar):
    """The gradient of :func:`env_action` pulled back: ``u_bar (B, H, 10)`` from ``a_bar``."""
    c0, c1, d, ns = np.empty(3), np.empty(3), np.empty(3), np.empty(4)
    c0b, db, tmp = np.empty(3), np.empty(3), np.empty(3)
    for b in range(u.shape[0]):
        for h in range(u.shape[1]):
            w, ab = u[b, h], a_bar[b, h]
            for i in range(3):
                u_bar[b, h, i] = ab[i] if -bound <= w[i] <= bound else 0.0
            u_bar[b, h, 9] = 0.0
            _columns(w, degenerate, c0, c1, d, ns)
            if ns[3] != 0.0:
                for i in range(3, 9):
                    u_bar[b, h, i] = 0.0
                continue
            n1, dot = ns[1], ns[2]
            div_norm_vjp(d, max(n1, floor), n1 >= floor, ab[6:9], db)
            cdb = c0[0] * db[0] + c0[1] * db[1] + c0[2] * db[2]
            for i in range(3):
                u_bar[b, h, 6 + i] = db[i] - c0[i] * cdb
                c0b[i] = ab[3 + i] - (dot * db[i] + w[6 + i] * cdb)
            n0 = ns[0]
            div_norm_vjp(w[3:6], max(n0, floor), n0 >= floor, c0b, tmp)
            for i in range(3):
                u_bar[b, h, 3 + i] = tmp[i]


@njit(**_OPT)
def guidance_step(x, grad, ok, step, clip, clip_p, clip_r, out):
    """The guidance step ``out = x - step * clip(grad)`` per row where ``ok`` (else ``out =
    x``), and ``ok`` cleared where ``out`` is not finite (a finite but overflowing step).

    ``x, grad (B, H, 10)`` in the sample's dtype, ``out`` the same; with ``clip`` each
    waypoint's position part (columns 0-2) is scaled to norm at most ``clip_p`` and its rot6d
    part (3-8) to at most ``clip_r``, directions kept (:func:`eadp.clip_per_waypoint`);
    the width column is not touched by the clip. The norm, the scaling and the step are
    computed in float64 and stored in ``out``'s dtype: torch's float32 ops to their rounding.
    """
    B, H, D = x.shape
    g = np.empty(D)
    for b in range(B):
        if not ok[b]:
            for h in range(H):
                for i in range(D):
                    out[b, h, i] = x[b, h, i]
            continue
        finite = True
        for h in range(H):
            for i in range(D):
                g[i] = grad[b, h, i]
            if clip:
                for lo, hi, bound in ((0, 3, clip_p), (3, 9, clip_r)):
                    s = 0.0
                    for i in range(lo, hi):
                        s += g[i] * g[i]
                    n = np.sqrt(s)
                    if n > bound:
                        f = bound / max(n, 1e-30)
                        for i in range(lo, hi):
                            g[i] *= f
            for i in range(D):
                v = x[b, h, i] - step * g[i]
                out[b, h, i] = v
                if not np.isfinite(out[b, h, i]):
                    finite = False
        if not finite:
            ok[b] = False
            for h in range(H):
                for i in range(D):
                    out[b, h, i] = x[b, h, i]
