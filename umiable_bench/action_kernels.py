"""Compiled screens for the env's checks (numba).

* :func:`clearly_valid`, for :func:`umiable_bench.actions.check_action_values`: whether every
  action of a batch is valid with a margin. Where it says yes the full check would pass, so a
  hot path (``step``, the guidance step's ``tracking_cost_grad``) may skip it; where it says
  no the full check runs and raises its message.
* :func:`state_fault`, the per-tick check of the simulated state in ``UmiEnv.step``: one
  call instead of a handful of numpy reductions (it decides exactly what they decided; the
  env words the message).
* :func:`tick_end`, the end of a control tick of ``UmiEnv.step``: the state check, with the
  tcp's pose kept for the step's tracking errors.
"""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def clearly_valid(a, bound, max_width, margin, eps, parallel_sin):
    """True when every waypoint of ``a (B, H, 10)`` is finite, within ``bound`` per position
    coordinate, its rot6d columns over twice ``eps`` in norm and over twice ``parallel_sin``
    apart, and its width within ``margin`` of ``[0, max_width]``: the checks of
    ``check_action_values`` with room for rounding."""
    for b in range(a.shape[0]):
        for h in range(a.shape[1]):
            w = a[b, h]
            for i in range(10):
                if not np.isfinite(w[i]):
                    return False
            for i in range(3):
                if abs(w[i]) > bound:
                    return False
            n0 = np.sqrt(w[3] * w[3] + w[4] * w[4] + w[5] * w[5])
            n1 = np.sqrt(w[6] * w[6] + w[7] * w[7] + w[8] * w[8])
            if n0 < 2 * eps or n1 < 2 * eps:
                return False
            x0 = w[4] * w[8] - w[5] * w[7]
            x1 = w[5] * w[6] - w[3] * w[8]
            x2 = w[3] * w[7] - w[4] * w[6]
            if np.sqrt(x0 * x0 + x1 * x1 + x2 * x2) < 2 * parallel_sin * n0 * n1:
                return False
            if w[9] < -margin or w[9] > max_width + margin:
                return False
    return True


STATE_OK, STATE_NON_FINITE, STATE_TOO_FAST = 0, -1, -2


@njit(cache=True, nogil=True)
def state_fault(warning_number, warnings, qpos, qvel, vmax_limit):
    """``(code, vmax)``: ``code`` is ``1 + i`` when MuJoCo's warning ``warnings[i]`` has
    fired (``warning_number`` is ``data.warning.number``), else ``STATE_NON_FINITE`` when a
    position or velocity is not finite (or the positions' sum overflows), else
    ``STATE_TOO_FAST`` when ``vmax = max |qvel|`` exceeds ``vmax_limit``, else ``STATE_OK``."""
    for i in range(warnings.shape[0]):
        if warning_number[warnings[i]] > 0:
            return i + 1, 0.0
    vmax = 0.0
    for v in qvel:
        if not np.isfinite(v):
            return STATE_NON_FINITE, np.nan
        if abs(v) > vmax:
            vmax = abs(v)
    total = 0.0
    for x in qpos:
        total += x
    if not np.isfinite(total):
        return STATE_NON_FINITE, vmax
    if vmax > vmax_limit:
        return STATE_TOO_FAST, vmax
    return STATE_OK, vmax


@njit(cache=True, nogil=True)
def tick_end(warning_number, warnings, qpos, qvel, vmax_limit, site_xpos, site_xmat, site, i, P, R):
    """:func:`state_fault` after tick ``i``, with the tcp site's position and rotation (as
    MuJoCo has them: ``site_xpos[site]``, ``site_xmat[site]``) copied to ``P[i]``, ``R[i]``."""
    for j in range(3):
        P[i, j] = site_xpos[site, j]
    for j in range(9):
        R[i, j] = site_xmat[site, j]
    return state_fault(warning_number, warnings, qpos, qvel, vmax_limit)
