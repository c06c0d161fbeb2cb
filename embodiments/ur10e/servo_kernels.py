"""The UR10e's 500 Hz joint servos (numba): one physics step's speed commands
(:func:`servo`) and the safety system's joint speed monitor (:func:`speed_monitor`).
``tests/oracles/ur10e_servo.py`` is the numpy loop they equal."""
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
