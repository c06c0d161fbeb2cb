"""The arms' forward kinematics and Jacobian, compiled (numba): Pinocchio's chain read from its
model once (``PinocchioArm.chain``) and evaluated without leaving numba, for the UR10e's IK
and the UAM's arm alike (``PinocchioArm.fk_jacobian_compiled``; Pinocchio's own values to
1e-12 in the tests)."""
from __future__ import annotations

from collections import namedtuple

import numpy as np
from numba import njit

# A serial revolute chain, as the kernels read it (``kinematics.PinocchioArm.chain``): each
# joint's axis (``kind`` 0-2 an axis of its frame, 3 any unit ``axis``), its placement in its
# parent's frame (``place_R``, ``place_p``) and the tool frame in the last joint's.
Chain = namedtuple("Chain", "kind axis place_R place_p tool_R tool_p")

_OPT = dict(cache=True, nogil=True)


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
def chain_fk_jacobian(q, chain, x, R, J):
    """The tcp position ``x (3,)``, rotation ``R (3, 3)`` and LOCAL_WORLD_ALIGNED Jacobian
    ``J (6, n)`` of a serial revolute chain at ``q (n,)``, as Pinocchio's forward kinematics
    computes them (``kinematics.PinocchioArm`` reads the chain from its model): joint ``i``
    sits at ``place_R[i], place_p[i]`` in its parent's frame and turns by ``q[i]`` about
    ``axis[i]`` (``kind[i]`` 0, 1, 2: the frame's x, y, z axis; 3: any unit axis, by
    Rodrigues); the tcp sits at ``tool_R, tool_p`` in the last joint's frame. Column ``i``
    of ``J`` is ``[z_i x (x - o_i); z_i]`` (``chain``: a :data:`Chain`)."""
    kind, axis, place_R, place_p = chain.kind, chain.axis, chain.place_R, chain.place_p
    n = q.shape[0]
    Rc = np.eye(3)
    pc = np.zeros(3)
    Rn = np.empty((3, 3))
    Rj = np.empty((3, 3))
    org = np.empty((n, 3))
    zs = np.empty((n, 3))
    for i in range(n):
        compose(Rc, pc, place_R[i], place_p[i], Rn, org[i])  # the joint's frame, before it turns
        c_, s_ = np.cos(q[i]), np.sin(q[i])
        if kind[i] == 3:
            u0, u1, u2 = axis[i, 0], axis[i, 1], axis[i, 2]
            t = 1.0 - c_
            Rj[0, 0], Rj[0, 1], Rj[0, 2] = c_ + t * u0 * u0, t * u0 * u1 - s_ * u2, t * u0 * u2 + s_ * u1
            Rj[1, 0], Rj[1, 1], Rj[1, 2] = t * u0 * u1 + s_ * u2, c_ + t * u1 * u1, t * u1 * u2 - s_ * u0
            Rj[2, 0], Rj[2, 1], Rj[2, 2] = t * u0 * u2 - s_ * u1, t * u1 * u2 + s_ * u0, c_ + t * u2 * u2
        else:
            a, b = (kind[i] + 1) % 3, (kind[i] + 2) % 3  # the plane the joint turns
            for r in range(3):
                for c in range(3):
                    Rj[r, c] = 0.0
            Rj[kind[i], kind[i]] = 1.0
            Rj[a, a], Rj[a, b], Rj[b, a], Rj[b, b] = c_, -s_, s_, c_
        for r in range(3):
            z = 0.0
            for k in range(3):
                z += Rn[r, k] * axis[i, k]
            zs[i, r] = z
            for c in range(3):
                a_ = 0.0
                for k in range(3):
                    a_ += Rn[r, k] * Rj[k, c]
                Rc[r, c] = a_
            pc[r] = org[i, r]
    compose(Rc, pc, chain.tool_R, chain.tool_p, R, x)
    for i in range(n):
        d0, d1, d2 = x[0] - org[i, 0], x[1] - org[i, 1], x[2] - org[i, 2]
        z0, z1, z2 = zs[i, 0], zs[i, 1], zs[i, 2]
        J[0, i] = z1 * d2 - z2 * d1
        J[1, i] = z2 * d0 - z0 * d2
        J[2, i] = z0 * d1 - z1 * d0
        J[3, i], J[4, i], J[5, i] = z0, z1, z2

@njit(**_OPT)
def chain_fk_jacobian_batch(q, chain, x, R, J):
    """:func:`chain_fk_jacobian` over a batch ``q (B, n)``."""
    for b in range(q.shape[0]):
        chain_fk_jacobian(q[b], chain, x[b], R[b], J[b])
