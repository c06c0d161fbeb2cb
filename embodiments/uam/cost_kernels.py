"""Compiled kernels of the UAM's tracking cost (numba): the end-effector residual of a batch of
candidate actions before the cost's QP, and its pull-back onto the actions (what
``UAM.tracking_cost_grad`` runs for EADP's guidance; ``UAM.tracking_cost``'s torch autograd is
the reference a test holds them to). Float64 without fast-math; the SO(3) helpers are
``umiable_bench.so3``'s. ``mpc_kernels`` holds the MPC's own kernels.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from umiable_bench.so3 import NORM_FLOOR, rot6d_columns, rot6d_columns_vjp

_OPT = dict(cache=True, nogil=True)


@njit(**_OPT)
def cost_residual(actions, idx, R_now, p_now, p_ee, R_ee, drift, r0):
    """The UAM cost's end-effector residual before the QP, ``r0 (B, N, 6)``, from env actions
    ``(B, 16, 10)``: waypoint ``idx[k]`` composed onto the current pose ``(R_now, p_now)``,
    then ``[p_ee - p_ref, rotation_error(R_ee, R_ref)] + drift[k]`` (``UAM.tracking_cost``)."""
    c0, c1, c2, d, ns = np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.empty(2)
    R, Rr, M = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
    for b in range(actions.shape[0]):
        for k in range(idx.shape[0]):
            a = actions[b, idx[k]]
            rot6d_columns(a[3:9], NORM_FLOOR, c0, c1, c2, d, ns)
            for i in range(3):
                R[i, 0], R[i, 1], R[i, 2] = c0[i], c1[i], c2[i]
            for i in range(3):
                for j in range(3):
                    Rr[i, j] = R_now[i, 0] * R[0, j] + R_now[i, 1] * R[1, j] + R_now[i, 2] * R[2, j]
                pr = R_now[i, 0] * a[0] + R_now[i, 1] * a[1] + R_now[i, 2] * a[2] + p_now[i]
                r0[b, k, i] = p_ee[i] - pr + drift[k, i]
            for i in range(3):  # M = Rr^T R_ee
                for j in range(3):
                    M[i, j] = Rr[0, i] * R_ee[0, j] + Rr[1, i] * R_ee[1, j] + Rr[2, i] * R_ee[2, j]
            r0[b, k, 3] = 0.5 * (M[2, 1] - M[1, 2]) + drift[k, 3]
            r0[b, k, 4] = 0.5 * (M[0, 2] - M[2, 0]) + drift[k, 4]
            r0[b, k, 5] = 0.5 * (M[1, 0] - M[0, 1]) + drift[k, 5]


@njit(**_OPT)
def cost_residual_vjp(actions, idx, R_now, R_ee, r0_bar, a_bar):
    """The gradient of :func:`cost_residual` pulled back: ``a_bar (B, 16, 10)`` (zero outside
    the costed waypoints and in the width) from ``r0_bar (B, N, 6)``; the same chain rule as
    torch's autograd through ``rot6d_to_mat_t``, the pose product and ``rotation_error_t``."""
    c0, c1, c2, d, ns = np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.empty(2)
    Mb, Rrb, Rb = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
    c0b, c1b, c2b, db, tmp = np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    a_bar[:] = 0.0
    for b in range(actions.shape[0]):
        for k in range(idx.shape[0]):
            j0 = idx[k]
            a = actions[b, j0]
            rot6d_columns(a[3:9], NORM_FLOOR, c0, c1, c2, d, ns)
            eb = r0_bar[b, k]
            Mb[:] = 0.0
            Mb[2, 1], Mb[1, 2] = 0.5 * eb[3], -0.5 * eb[3]
            Mb[0, 2], Mb[2, 0] = 0.5 * eb[4], -0.5 * eb[4]
            Mb[1, 0], Mb[0, 1] = 0.5 * eb[5], -0.5 * eb[5]
            for i in range(3):  # Rr_bar = R_ee Mb^T
                for j in range(3):
                    Rrb[i, j] = R_ee[i, 0] * Mb[j, 0] + R_ee[i, 1] * Mb[j, 1] + R_ee[i, 2] * Mb[j, 2]
            for i in range(3):  # R_bar = R_now^T Rr_bar; p_bar = R_now^T (-r0_bar[:3])
                for j in range(3):
                    Rb[i, j] = R_now[0, i] * Rrb[0, j] + R_now[1, i] * Rrb[1, j] + R_now[2, i] * Rrb[2, j]
                a_bar[b, j0, i] += -(R_now[0, i] * eb[0] + R_now[1, i] * eb[1] + R_now[2, i] * eb[2])
            rot6d_columns_vjp(a[3:9], NORM_FLOOR, c0, c1, c2, d, ns, Rb, a_bar[b, j0, 3:9], c0b, c1b, c2b, db, tmp)
