"""The UR10e's 500 Hz joint servos in numpy, step by step: the twin of ``UR10e.physics_step``
(``servo_kernels.servo`` and ``speed_monitor``), checked in ``tests/test_ur10e.py``."""
from __future__ import annotations

import mujoco
import numpy as np

from umiable_bench.embodiments.ur10e.robot import (JOINTS, PROTECTIVE_STOP_SPEED, QD_MAX, SERVO_ACCEL, SERVO_GAIN,
                                             SERVO_SPEED, _stop_message)
from umiable_bench.reference import CONTROL_DT


def servo_steps(arm, model, data, nstep: int) -> None:
    """``nstep`` physics steps of ``arm`` (a ``UR10e``): each joint's speed command is the
    commanded path's speed plus a position correction toward the path (interpolated linearly
    within the tick), clipped to the servo speed and rate-limited; the drive's command
    compensates the joint's friction and saturates in its speed error; a joint past the
    protective-stop speed stops the arm."""
    h = model.opt.timestep
    n_tick = int(round(CONTROL_DT / h))
    for _ in range(nstep):
        arm._substep += 1
        frac = min(arm._substep, n_tick) / n_tick
        target = arm._tick_start + frac * arm._tick_dq
        v = np.clip(arm.v_cmd + SERVO_GAIN * (target - data.qpos[arm.qadr]), -SERVO_SPEED * QD_MAX,
                    SERVO_SPEED * QD_MAX)
        arm._servo_cmd = np.clip(v, arm._servo_cmd - SERVO_ACCEL * h, arm._servo_cmd + SERVO_ACCEL * h)
        if arm._protective_stop is not None:
            arm._servo_cmd = np.zeros(len(JOINTS))  # brake at full torque
        v_now = data.qvel[arm.dadr]
        data.ctrl[arm.act_v] = v_now + np.clip(arm._servo_cmd * arm._friction_comp - v_now,
                                               -arm._servo_span, arm._servo_span)
        mujoco.mj_step(model, data)
        ratio = np.abs(data.qvel[arm.dadr]) / QD_MAX
        if arm._protective_stop is None and ratio.max() > PROTECTIVE_STOP_SPEED:
            j = int(np.argmax(ratio))
            arm._protective_stop = _stop_message(j, ratio[j], data.time)
