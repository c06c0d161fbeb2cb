"""The UR10e's control ticks over a span in one compiled call (numba): each tick the 50 Hz IK
step and its bookkeeping (``ik_kernels.control_tick``), the fingers' command, the ten 500 Hz
servo steps with MuJoCo's own ``mj_step`` (``servo_kernels.servo_steps``) and the env's state
check and tcp pose (``action_kernels.tick_end``): what ``UmiEnv.step`` does per tick through
``UR10e.control`` and ``UR10e.physics_step``, operation for operation, without the interpreter
between the ticks. ``UR10e.tick_runner`` calls it and words what it reports."""
from __future__ import annotations

import numpy as np
from numba import njit

from umiable_bench.action_kernels import STATE_OK, tick_end
from umiable_bench.embodiments.ik_kernels import control_tick
from umiable_bench.embodiments.servo_kernels import servo_steps


@njit(cache=True, nogil=True)
def ur10e_ticks(i0, i1, p_ref, R_ref, q_cmd, v_cmd, tick_start, tick_dq, active, use_guess, status, dt, kind, axis,
                place_R, place_p, tool_R, tool_p, W, reg, mu, q_posture, vel, acc, lower, upper, qadr, dadr, act,
                servo_cmd, friction_comp, span, v_limit, accel, gain, h, n_tick, state, qd_max, stop_speed, stop,
                mj_step, m_addr, d_addr, nstep, ctrl, fingers, finger_cmd, warning_number, warnings, qpos, qvel,
                vmax_limit, site_xpos, site_xmat, site, P, R):
    """Ticks ``i0 .. i1 - 1`` toward the base-frame reference ``p_ref (G, 3)``, ``R_ref (G, 3,
    3)`` on the 50 Hz grid (tick ``i`` toward point ``i + 1``, the last held), on the commanded
    path ``q_cmd``, ``v_cmd`` and the servos' ``tick_start``, ``tick_dq``, updated in place as
    ``UR10e.control`` replaces them; ``active (1, n)`` and ``use_guess[0]`` are the IK's warm
    start, updated where a tick's step is taken, and ``status[i - i0]`` its saturated joints and
    following error. A tick whose IK step ``control_tick`` declines is not run: the span ends
    before it. It also ends after a tick whose state check is not ``STATE_OK`` or in which the
    speed monitor stopped the arm (``stop[0] >= 0``, as ``servo_steps`` writes it). Returns
    ``(ticks run, code, vmax)``, the last two of the last tick run."""
    n = q_cmd.shape[0]
    q_next, v_next, dq, out = np.empty(n), np.empty(n), np.empty(n), np.empty(2)
    trial = np.empty((1, n), np.int64)
    code, vmax, last = STATE_OK, 0.0, p_ref.shape[0] - 1
    for i in range(i0, i1):
        k = min(i + 1, last)
        for j in range(n):
            trial[0, j] = active[0, j]
        if control_tick(q_cmd, v_cmd, dt, p_ref[k], R_ref[k], kind, axis, place_R, place_p, tool_R, tool_p, W, reg,
                        mu, q_posture, vel, acc, lower, upper, trial, use_guess[0], qpos, qadr, q_next, v_next, dq,
                        out) != 1:
            return i - i0, code, vmax
        for j in range(n):
            active[0, j] = trial[0, j]
            tick_start[j] = q_cmd[j]
            tick_dq[j] = dq[j]
            q_cmd[j] = q_next[j]
            v_cmd[j] = v_next[j]
        use_guess[0] = True
        status[i - i0, 0], status[i - i0, 1] = out[0], out[1]
        for j in range(fingers.shape[0]):
            ctrl[fingers[j]] = finger_cmd[i + 1]
        state[0] = 0.0  # the tick's substep
        stop[0] = -1.0
        servo_steps(mj_step, m_addr, d_addr, nstep, qpos, qvel, ctrl, qadr, dadr, act, tick_start, tick_dq, v_cmd,
                    servo_cmd, friction_comp, span, v_limit, accel, gain, h, n_tick, state, qd_max, stop_speed, stop)
        code, vmax = tick_end(warning_number, warnings, qpos, qvel, vmax_limit, site_xpos, site_xmat, site, i, P, R)
        if code != STATE_OK or stop[0] >= 0:
            return i - i0 + 1, code, vmax
    return i1 - i0, code, vmax
