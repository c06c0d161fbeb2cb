"""The UR10e's 500 Hz joint servos (numba): one physics step's speed commands
(:func:`servo`), the safety system's joint speed monitor (:func:`speed_monitor`) and a tick's
physics steps in one call with MuJoCo's own ``mj_step`` inside (:func:`servo_steps`).
``UR10e._physics_step_reference`` is the numpy loop they equal."""
from __future__ import annotations

from numba import njit

_OPT = dict(cache=True, nogil=True)


@njit(**_OPT)
def servo(qpos, qvel, ctrl, qadr, dadr, act, tick_start, tick_dq, v_cmd, servo_cmd, friction_comp, span,
          v_limit, accel, gain, h, n_tick, state):
    """One physics step of the UR10e's joint servos (``UR10e._physics_step_reference`` is the
    numpy original, which this equals operation for operation): the path's target
    interpolated within the tick, the speed command ``v_cmd + gain (target - q)`` clipped to
    ``+-v_limit`` and rate-limited by ``accel h``, zero after a protective stop, and the drive's
    command, saturated in its speed error. ``state``: the substep counter (advanced here) and
    the stop flag (> 0 once stopped); ``servo_cmd`` is updated in place."""
    state[0] += 1.0
    frac = min(state[0], float(n_tick)) / n_tick
    for i in range(qadr.shape[0]):
        target = tick_start[i] + frac * tick_dq[i]
        v = min(max(v_cmd[i] + gain * (target - qpos[qadr[i]]), -v_limit[i]), v_limit[i])
        lo, hi = servo_cmd[i] - accel[i] * h, servo_cmd[i] + accel[i] * h
        c = min(max(v, lo), hi)
        if state[1] > 0.0:
            c = 0.0  # brake at full torque
        servo_cmd[i] = c
        v_now = qvel[dadr[i]]
        ctrl[act[i]] = v_now + min(max(c * friction_comp[i] - v_now, -span[i]), span[i])


@njit(**_OPT)
def speed_monitor(qvel, dadr, qd_max, limit):
    """The first joint at the largest speed ratio ``|qd| / qd_max`` if that ratio exceeds
    ``limit`` (the safety system's joint speed monitor), else -1."""
    worst, j = -1.0, -1
    for i in range(dadr.shape[0]):
        r = abs(qvel[dadr[i]]) / qd_max[i]
        if r > worst:
            worst, j = r, i
    return j if worst > limit else -1


@njit(**_OPT)
def servo_steps(mj_step, m_addr, d_addr, nstep, qpos, qvel, ctrl, qadr, dadr, act, tick_start, tick_dq, v_cmd,
                servo_cmd, friction_comp, span, v_limit, accel, gain, h, n_tick, state, qd_max, stop_speed, stop):
    """``nstep`` physics steps of the UR10e's servos in one call (``UR10e.physics_step``'s loop,
    step for step): :func:`servo`, MuJoCo's ``mj_step`` on the model and data at ``m_addr``,
    ``d_addr`` (``mj_step`` is ``native.MJ_STEP``, an argument rather than a global so that
    numba can cache this; ``qpos .. ctrl`` are views of that data) and, until a
    protective stop, :func:`speed_monitor`. A stop sets the flag ``state[1]``, writes its
    joint, speed ratio and step (0 .. nstep - 1) to ``stop`` and the remaining steps brake."""
    for k in range(nstep):
        servo(qpos, qvel, ctrl, qadr, dadr, act, tick_start, tick_dq, v_cmd, servo_cmd, friction_comp, span,
              v_limit, accel, gain, h, n_tick, state)
        mj_step(m_addr, d_addr)
        if state[1] <= 0.0:
            j = speed_monitor(qvel, dadr, qd_max, stop_speed)
            if j >= 0:
                state[1] = 1.0
                stop[0], stop[1], stop[2] = j, abs(qvel[dadr[j]]) / qd_max[j], k
