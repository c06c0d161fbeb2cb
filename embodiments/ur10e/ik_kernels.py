"""The UR10e's velocity-limited IK, compiled (numba): one step's box QPs for a batch
(:func:`qp_terms`, solved exactly by ``box_qp.solve_batch``), the whole forward rollout in one
call (:func:`rollout`) and the 50 Hz control step (:func:`control_qp`, :func:`control_tick`).
The mathematics is documented in ``ik.py``; this file only executes it, in float64 without
fast-math. The rollout's adjoint and the tracking cost are ``cost_kernels``'s."""
from __future__ import annotations

from collections import namedtuple

import numpy as np
from numba import njit

from umiable_bench.embodiments.box_qp import solve_batch
from umiable_bench.embodiments.kinematics_kernels import Chain, chain_fk_jacobian_batch  # noqa: F401
from umiable_bench.so3 import log_into

_OPT = dict(cache=True, nogil=True)

# which bound of the box is in force for a variable: a constant (the speed limit), the joint
# limit (it moves with q) or the acceleration limit (it moves with the previous step)
BOUND_SPEED, BOUND_JOINT, BOUND_ACCEL = 0, 1, 2

# The IK-QP's weights and boxes for one control period (``VelocityLimitedIK.kernel_args``): the
# task weights ``W (6,)``, the damping plus posture weight ``reg``, the posture weight ``mu``
# and posture, the speed and acceleration steps per period and the joint limits.
IKParams = namedtuple("IKParams", "W reg mu q_posture vel acc lower upper")


@njit(**_OPT)
def qp_terms(q, dq_prev, x, R, J, p_ref, R_ref, ik, H, g, lo, hi, e, phi, kind_lo, kind_hi):
    """The IK-QP of every batch row (outputs in the trailing arrays, batch first).

    The box of each joint is the tightest of the speed limit ``+-vel``, the acceleration
    limit ``dq_prev +- acc`` and the joint limits; ``kind_lo``/``kind_hi`` say which is in
    force (``BOUND_*``); ``ik``: the :data:`IKParams`."""
    W, reg, mu, q_posture, vel, acc, lower, upper = ik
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
        log_into(M, ph)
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
def rollout(q0, dq_prev0, p_ref, R_ref, chain, ik, H, J_t, e, phi, dq, active, kind_lo, kind_hi, J_next, R_next, ok,
            xs):
    """``VelocityLimitedIK.rollout``'s forward pass in one call (its ``active_set`` solver):
    ``T`` steps from ``q0, dq_prev0 (B, n)`` on the references ``p_ref (T, B, 3)``,
    ``R_ref (T, B, 3, 3)``, each step's QP (:func:`qp_terms`) solved exactly from the previous
    step's active set (the first from the clipped unconstrained minimiser), the kinematics by
    :func:`chain_fk_jacobian`. Writes the tape (``H ... ok``, step-major) and the predicted
    tcp positions ``xs (B, T, 3)``; the rotations are ``R_next``."""
    T, B = p_ref.shape[0], p_ref.shape[1]
    n = q0.shape[1]
    q = q0.copy()
    dq_prev = dq_prev0.copy()
    x, R, J = np.empty((B, 3)), np.empty((B, 3, 3)), np.empty((B, 6, n))
    g, lo, hi = np.empty((B, n)), np.empty((B, n)), np.empty((B, n))
    chain_fk_jacobian_batch(q, chain, x, R, J)
    for t in range(T):
        qp_terms(q, dq_prev, x, R, J, p_ref[t], R_ref[t], ik, H[t], g, lo, hi, e[t], phi[t], kind_lo[t], kind_hi[t])
        J_t[t] = J
        if t > 0:
            active[t] = active[t - 1]
        solve_batch(H[t], g, lo, hi, active[t], t > 0, dq[t], ok[t])
        for b in range(B):
            for i in range(n):
                q[b, i] = q[b, i] + dq[t, b, i]
                dq_prev[b, i] = dq[t, b, i]
        chain_fk_jacobian_batch(q, chain, x, R, J)
        for b in range(B):
            for r in range(3):
                xs[b, t, r] = x[b, r]
        J_next[t] = J
        R_next[t] = R

@njit(**_OPT)
def control_qp(q, dq_prev, p_ref, R_ref, chain, ik, active, use_guess, H, g, lo, hi, e, dq):
    """One 50 Hz IK step of one configuration (arrays of batch 1) in one call: the kinematics
    (:func:`chain_fk_jacobian`), the QP (:func:`qp_terms`, whose data stay in ``H ... e`` for a
    fallback) and its exact solution ``dq`` from the active set ``active`` (``use_guess``; else
    from the clipped unconstrained minimiser), updated in place. True when the KKT conditions
    hold: ``VelocityLimitedIK.control_step``'s ``active_set`` path, operation for operation."""
    n = q.shape[1]
    x, R, J = np.empty((1, 3)), np.empty((1, 3, 3)), np.empty((1, 6, n))
    chain_fk_jacobian_batch(q, chain, x, R, J)
    phi, klo, khi = np.empty((1, 3)), np.empty((1, n), np.int8), np.empty((1, n), np.int8)
    qp_terms(q, dq_prev, x, R, J, p_ref, R_ref, ik, H, g, lo, hi, e, phi, klo, khi)
    ok = np.empty(1, np.bool_)
    solve_batch(H, g, lo, hi, active, use_guess, dq, ok)
    return ok[0]

@njit(**_OPT)
def control_tick(q, v, dt, p_ref, R_ref, chain, ik, active, use_guess, qpos, qadr, q_next, v_next, tick_dq, out):
    """``UR10e.control``'s tick on the commanded path ``(q, v)`` (``(n,)``) toward the
    base-frame reference ``p_ref (3,)``, ``R_ref (3, 3)`` in one call: :func:`control_qp`
    (from the active set ``active (1, n)``, updated in place), then what the method does with
    its step ``dq``: ``q_next = q + dq``, ``v_next = dq / dt``, ``tick_dq = dq``, and in
    ``out`` the joints at a bound of the step (``VelocityLimitedIK._step_status``) and the
    following error ``max |q - qpos[qadr]|`` (NaN if any is). Returns 1 when done, 0 when the
    exact solver did not settle and -1 for a non-finite input (nothing written but ``active``:
    the caller then takes ``VelocityLimitedIK.control_step``, which falls back or raises)."""
    n = q.shape[0]
    for i in range(n):
        if not (np.isfinite(q[i]) and np.isfinite(v[i])):
            return -1
    for i in range(3):
        if not np.isfinite(p_ref[i]):
            return -1
        for j in range(3):
            if not np.isfinite(R_ref[i, j]):
                return -1
    q2, dq_prev, p2, R2 = np.empty((1, n)), np.empty((1, n)), np.empty((1, 3)), np.empty((1, 3, 3))
    for i in range(n):
        q2[0, i] = q[i]
        dq_prev[0, i] = v[i] * dt
    for i in range(3):
        p2[0, i] = p_ref[i]
        for j in range(3):
            R2[0, i, j] = R_ref[i, j]
    H, g, lo, hi = np.empty((1, n, n)), np.empty((1, n)), np.empty((1, n)), np.empty((1, n))
    e, dq = np.empty((1, 6)), np.empty((1, n))
    if not control_qp(q2, dq_prev, p2, R2, chain, ik, active, use_guess, H, g, lo, hi, e, dq):
        return 0
    saturated = 0
    follow = 0.0
    for i in range(n):
        d = dq[0, i]
        if d <= lo[0, i] + 1e-9 or d >= hi[0, i] - 1e-9:
            saturated += 1
        f = abs(q[i] - qpos[qadr[i]])
        if f != f or follow != follow:
            follow = np.nan
        elif i == 0 or f > follow:
            follow = f
        tick_dq[i] = d
        q_next[i] = q[i] + d
        v_next[i] = d / dt
    out[0] = saturated
    out[1] = follow
    return 1
