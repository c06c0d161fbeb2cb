"""The arithmetic of :meth:`umiable_bench.reference.Reference.from_action`, compiled (numba).

``from_action`` runs once per env step: a hundred-odd numpy calls on arrays of 3 to 81 rows,
about 0.3-0.45 ms, which on the Oracle is a twentieth of a step's time. These kernels do the
same arithmetic in the same order, so the reference they make is numpy's bit for bit:

* every elementwise operation is one IEEE operation (``+ - * /`` and ``sqrt`` round
  correctly everywhere), done in the order numpy's expressions give;
* numpy's reductions along a last axis of 3 or 4 (the norms, the dot products of
  ``np.sum``) add the terms left to right, as ``_sum3`` and ``_sum4`` do (its iterator puts
  the batch axis innermost; tests/test_reference.py holds the two paths equal);
* what may round differently from one machine to another stays numpy's: the anchor's
  product with the relative poses (``@``, BLAS's kernel for the CPU) and ``arccos`` and
  ``sin`` (numpy's SIMD versions on some CPUs, libm's on others) are called between the
  kernels on arrays of the same shape and layout as numpy's expressions make;
* the one decision that reads BLAS's rounding, the sign of consecutive quaternions' dot
  product (``np.dot``), is left to ``np.dot`` where it is too near zero for the sum here to
  be sure of it (:func:`quats` returns the first such pair).

Nothing here checks input: ``from_action``'s caller has validated the action.
"""
from __future__ import annotations

import numpy as np
from numba import njit

# a dot product of two unit quaternions summed in another order differs by a few 1e-16 at
# most: past this its sign is the same in any order
_SIGN_SURE = 1e-10


@njit(cache=True, nogil=True, inline="always")
def _sum3(a0, a1, a2):
    return (a0 + a1) + a2


@njit(cache=True, nogil=True, inline="always")
def _sum4(a0, a1, a2, a3):
    return ((a0 + a1) + a2) + a3


@njit(cache=True, nogil=True, inline="always")
def _floor(n, tiny):
    """``np.maximum(n, tiny)``, NaN kept."""
    return tiny if n < tiny else n


@njit(cache=True, nogil=True)
def relative_poses(action, tiny, out):
    """``geometry.vec9_to_pose(action[:, :9])`` into ``out (H, 4, 4)``: Gram-Schmidt on the
    rot6d columns (``rot6d_to_mat``) and the position."""
    for h in range(action.shape[0]):
        a = action[h]
        n0 = np.sqrt(_sum3(a[3] * a[3], a[4] * a[4], a[5] * a[5]))
        m0 = _floor(n0, tiny)
        c00, c01, c02 = a[3] / m0, a[4] / m0, a[5] / m0
        d = _sum3(c00 * a[6], c01 * a[7], c02 * a[8])
        u0, u1, u2 = a[6] - d * c00, a[7] - d * c01, a[8] - d * c02
        m1 = _floor(np.sqrt(_sum3(u0 * u0, u1 * u1, u2 * u2)), tiny)
        c10, c11, c12 = u0 / m1, u1 / m1, u2 / m1
        T = out[h]
        T[0, 0], T[1, 0], T[2, 0] = c00, c01, c02
        T[0, 1], T[1, 1], T[2, 1] = c10, c11, c12
        T[0, 2] = c01 * c12 - c02 * c11
        T[1, 2] = c02 * c10 - c00 * c12
        T[2, 2] = c00 * c11 - c01 * c10
        T[0, 3], T[1, 3], T[2, 3] = a[0], a[1], a[2]
        T[3, 0] = T[3, 1] = T[3, 2] = 0.0
        T[3, 3] = 1.0


@njit(cache=True, nogil=True)
def quats(T_anchor, T_world, tiny, positions, rotations, q):
    """The anchor and the waypoints' positions ``(H + 1, 3)``, rotations ``(H + 1, 3, 3)``
    and unit quaternions ``q (H + 1, 4)`` (``geometry.mat_to_quat``: Shepperd's candidate
    with the largest denominator, normalised, ``w >= 0``), each in the hemisphere of the one
    before. Returns ``-1``, or the first ``i`` whose dot product with quaternion ``i - 1``
    is too near zero to decide its sign here: ``q[i:]`` are then not flipped yet."""
    n = q.shape[0]
    dens = np.empty(4)
    for k in range(n):
        T = T_anchor if k == 0 else T_world[k - 1]
        for r in range(3):
            positions[k, r] = T[r, 3]
            for c in range(3):
                rotations[k, r, c] = T[r, c]
        r00, r01, r02 = T[0, 0], T[0, 1], T[0, 2]
        r10, r11, r12 = T[1, 0], T[1, 1], T[1, 2]
        r20, r21, r22 = T[2, 0], T[2, 1], T[2, 2]
        dens[0] = 1 + r00 + r11 + r22
        dens[1] = 1 + r00 - r11 - r22
        dens[2] = 1 - r00 + r11 - r22
        dens[3] = 1 - r00 - r11 + r22
        # np.argmax: the first largest; a NaN is taken and ends the search
        best, top = 0, dens[0]
        if not np.isnan(top):
            for j in range(1, 4):
                if not dens[j] <= top:
                    best, top = j, dens[j]
                    if np.isnan(top):
                        break
        if best == 0:
            x0, x1, x2, x3 = dens[0], r21 - r12, r02 - r20, r10 - r01
        elif best == 1:
            x0, x1, x2, x3 = r21 - r12, dens[1], r01 + r10, r02 + r20
        elif best == 2:
            x0, x1, x2, x3 = r02 - r20, r01 + r10, dens[2], r12 + r21
        else:
            x0, x1, x2, x3 = r10 - r01, r02 + r20, r12 + r21, dens[3]
        m = _floor(np.sqrt(_sum4(x0 * x0, x1 * x1, x2 * x2, x3 * x3)), tiny)
        x0, x1, x2, x3 = x0 / m, x1 / m, x2 / m, x3 / m
        if x0 < 0:
            x0, x1, x2, x3 = -x0, -x1, -x2, -x3
        q[k, 0], q[k, 1], q[k, 2], q[k, 3] = x0, x1, x2, x3
    for k in range(1, n):
        d = _sum4(q[k, 0] * q[k - 1, 0], q[k, 1] * q[k - 1, 1], q[k, 2] * q[k - 1, 2], q[k, 3] * q[k - 1, 3])
        if not abs(d) >= _SIGN_SURE:
            return k
        if d < 0:
            for j in range(4):
                q[k, j] = -q[k, j]
    return -1


@njit(cache=True, nogil=True)
def slerp_dots(q, seg, dot):
    """``np.clip(np.sum(q[seg] * q[seg + 1], axis=-1), -1, 1)`` into ``dot``: the cosines
    that :func:`umiable_bench.geometry.slerp_quat` takes the arccos of."""
    for g in range(seg.shape[0]):
        a, b = q[seg[g]], q[seg[g] + 1]
        x = _sum4(a[0] * b[0], a[1] * b[1], a[2] * b[2], a[3] * b[3])
        if x < -1.0:
            x = -1.0
        if x > 1.0:
            x = 1.0
        dot[g] = x


@njit(cache=True, nogil=True)
def grid(positions, q, widths, seg, s, one_minus_s, theta, sin_t, sin0, sin1, tiny,
         grid_positions, grid_quats, grid_widths, grid_rotations):
    """The 50 Hz grid from the interval ``seg`` and fraction ``s`` of each grid time: linear
    positions and widths, the slerp of the interval's quaternions (``slerp_quat``'s weights
    from ``theta = arccos(dot)``, ``sin_t = sin(theta)``, ``sin0 = sin((1 - s) theta)`` and
    ``sin1 = sin(s theta)``, which numpy computed), and their rotation matrices
    (``geometry.quat_to_mat``)."""
    for g in range(seg.shape[0]):
        i, sg, rg = seg[g], s[g], one_minus_s[g]
        for c in range(3):
            grid_positions[g, c] = rg * positions[i, c] + sg * positions[i + 1, c]
        grid_widths[g] = rg * widths[i] + sg * widths[i + 1]
        if theta[g] < 1e-6:
            w0, w1 = rg, sg
        else:
            w0, w1 = sin0[g] / sin_t[g], sin1[g] / sin_t[g]
        a, b = q[i], q[i + 1]
        x0, x1 = w0 * a[0] + w1 * b[0], w0 * a[1] + w1 * b[1]
        x2, x3 = w0 * a[2] + w1 * b[2], w0 * a[3] + w1 * b[3]
        n = np.sqrt(_sum4(x0 * x0, x1 * x1, x2 * x2, x3 * x3))
        w, x, y, z = x0 / n, x1 / n, x2 / n, x3 / n
        grid_quats[g, 0], grid_quats[g, 1], grid_quats[g, 2], grid_quats[g, 3] = w, x, y, z
        m = _floor(np.sqrt(_sum4(w * w, x * x, y * y, z * z)), tiny)
        w, x, y, z = w / m, x / m, y / m, z / m
        R = grid_rotations[g]
        R[0, 0] = 1 - 2 * (y * y + z * z)
        R[0, 1] = 2 * (x * y - w * z)
        R[0, 2] = 2 * (x * z + w * y)
        R[1, 0] = 2 * (x * y + w * z)
        R[1, 1] = 1 - 2 * (x * x + z * z)
        R[1, 2] = 2 * (y * z - w * x)
        R[2, 0] = 2 * (x * z - w * y)
        R[2, 1] = 2 * (y * z + w * x)
        R[2, 2] = 1 - 2 * (x * x + y * y)
