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

from umiable_bench.so3 import rot6d_columns, rot6d_columns_vjp

_OPT = dict(cache=True, nogil=True)


@njit(**_OPT)
def _columns(u, degenerate, c0, c1, c2, d, ns):
    """The rot6d columns of one waypoint ``u (10,)`` (``so3.rot6d_columns``, norms floored at
    ``degenerate``) and whether it is degenerate by the env's own test (a column under 1e-3
    in norm, the two closer to parallel than a sine of 2e-3, or a non-finite entry)."""
    rot6d_columns(u[3:9], degenerate, c0, c1, c2, d, ns)
    n0 = ns[0]
    nb = np.sqrt(u[6] * u[6] + u[7] * u[7] + u[8] * u[8])
    x0 = u[4] * u[8] - u[5] * u[7]
    x1 = u[5] * u[6] - u[3] * u[8]
    x2 = u[3] * u[7] - u[4] * u[6]
    sin = np.sqrt(x0 * x0 + x1 * x1 + x2 * x2) / max(n0 * nb, 1e-30)
    finite = True
    for i in range(3, 9):
        finite = finite and np.isfinite(u[i])
    return (n0 < 1e-3) or (nb < 1e-3) or (sin < 2e-3) or not finite


@njit(**_OPT)
def env_action(u, bound, max_width, degenerate, out):
    """``eadp.env_action`` of un-normalised candidates ``u (B, H, 10)`` into ``out``."""
    c0, c1, c2, d, ns = np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.empty(2)
    for b in range(u.shape[0]):
        for h in range(u.shape[1]):
            w = u[b, h]
            for i in range(3):
                out[b, h, i] = min(bound, max(-bound, w[i]))
            if _columns(w, degenerate, c0, c1, c2, d, ns):
                for i in range(6):
                    out[b, h, 3 + i] = 0.0
                out[b, h, 3], out[b, h, 7] = 1.0, 1.0
            else:
                for i in range(3):
                    out[b, h, 3 + i], out[b, h, 6 + i] = c0[i], c1[i]
            out[b, h, 9] = min(max_width, max(0.0, w[9]))


@njit(**_OPT)
def env_action_vjp(u, a_bar, bound, degenerate, floor, u_bar):
    """The gradient of :func:`env_action` pulled back: ``u_bar (B, H, 10)`` from ``a_bar``
    (``so3.rot6d_columns_vjp`` with the columns' cotangents and none on the third)."""
    c0, c1, c2, d, ns = np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.empty(2)
    Rb = np.zeros((3, 3))
    c0b, c1b, c2b, db, tmp = np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    for b in range(u.shape[0]):
        for h in range(u.shape[1]):
            w, ab = u[b, h], a_bar[b, h]
            for i in range(3):
                u_bar[b, h, i] = ab[i] if -bound <= w[i] <= bound else 0.0
            u_bar[b, h, 9] = 0.0
            for i in range(3, 9):
                u_bar[b, h, i] = 0.0
            if _columns(w, degenerate, c0, c1, c2, d, ns):
                continue
            for i in range(3):
                Rb[i, 0], Rb[i, 1] = ab[3 + i], ab[6 + i]
            rot6d_columns_vjp(w[3:9], floor, c0, c1, c2, d, ns, Rb, u_bar[b, h, 3:9], c0b, c1b, c2b, db, tmp)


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
