"""The UR10e's compiled paths against the code they replaced: the IK step's warm start, the
native servo loop, the one-call tick and the span of ticks in one call (``UR10e.tick_runner``)."""
import gymnasium as gym
import numpy as np
import pytest

from umiable_bench.embodiments import ik_kernels
from umiable_bench.embodiments.ur10e import QD_MAX
from umiable_bench.reference import Reference
from conftest import SATURATING, counted_tick_runner, hold_action, step_action


@pytest.mark.parametrize("dx,yaw,axis", SATURATING[:2])
def test_the_ik_step_from_the_last_active_set_is_proxsuites_polished_step(dx, yaw, axis):
    """The 50 Hz IK step warm-started from the last tick's active set (the compiled code's)
    and from ProxSuite's solution (the reference's) is the same exact solution, bit for bit,
    on references that saturate the speed and acceleration limits."""
    runs = {}
    for warm_start in ("active_set", "proxsuite"):
        env = gym.make("umiable/PegInHole-UR10e-v0")
        env.reset(seed=1)
        u = env.unwrapped
        u.embodiment.warm_start = warm_start
        a = step_action(dx, yaw, axis, u.gripper.width(u.data))
        qs, sat = [], 0
        for _ in range(3):
            *_, info = env.step(a)
            qs.append(np.concatenate([u.data.qpos, u.data.qvel, u.data.ctrl, u.embodiment.q_cmd]))
            sat = max(sat, info["controller"]["saturated_joints"])
        runs[warm_start] = np.array(qs), sat
    (q1, s1), (q0, s0) = runs["active_set"], runs["proxsuite"]
    assert s1 == s0 and s1 > 0  # bounds were active
    np.testing.assert_array_equal(q1, q0)


def test_the_native_step_switch_refuses_a_bad_value(monkeypatch):
    from umiable_bench.embodiments import native

    monkeypatch.setenv(native._SWITCH, "yes")
    with pytest.raises(ValueError, match="UMIABLE_NATIVE_STEP='yes': expected 0 or 1"):
        native.native_step_enabled()
    monkeypatch.setenv(native._SWITCH, "0")
    assert not native.native_step_enabled()
    monkeypatch.setenv(native._SWITCH, "1")
    assert native.native_step_enabled() == (native.MJ_STEP is not None)


@pytest.mark.parametrize("dx,yaw,axis", SATURATING[:2])
def test_compiled_servo_loop_equals_its_numpy_reference(dx, yaw, axis):
    """The 500 Hz servo loop compiled (``ik_kernels.servo``, ``speed_monitor``) against the
    numpy loop it replaced (``compiled = False``), on references that saturate the speed and
    acceleration limits and on a protective stop: the same operations in the same order, so
    the same trajectory (to 1e-12; bit for bit where measured). The native loop (the whole
    tick in one call, MuJoCo's C ``mj_step`` inside: ``embodiments/native.py``) is the
    compiled loop through the bindings bit for bit, its stop's message included."""
    from umiable_bench.embodiments.native import native_step_enabled

    runs = {}
    for compiled, native in ((True, True), (True, False), (False, False)):
        env = gym.make("umiable/PegInHole-UR10e-v0")
        env.reset(seed=1)
        u = env.unwrapped
        u.embodiment.compiled = compiled
        assert u.embodiment._native == native_step_enabled()
        u.embodiment._native = native
        a = step_action(dx, yaw, axis, u.gripper.width(u.data))
        qs = []
        for _ in range(2):
            env.step(a)
            qs.append(np.concatenate([u.data.qpos, u.data.qvel, u.data.ctrl, [u.data.time]]))
        u.data.qvel[u.embodiment.dadr[2]] = 1.05 * QD_MAX[2]  # the elbow flung: a protective stop
        _, _, terminated, _, info = env.step(a)
        qs.append(np.concatenate([u.data.qpos, u.data.qvel, u.data.ctrl, [u.data.time]]))
        runs[compiled, native] = (np.array(qs), terminated, info.get("failure"))
    (qn, tn, fn), (q1, t1, f1), (q0, t0, f0) = runs[True, True], runs[True, False], runs[False, False]
    assert t1 and t0 and f1 == f0 and f1.startswith("protective stop: ")
    assert np.abs(q1 - q0).max() <= 1e-12
    assert tn and fn == f1
    np.testing.assert_array_equal(qn, q1)


@pytest.mark.parametrize("dx,yaw,axis", SATURATING[:3])
def test_the_tick_in_one_call_is_the_ik_step_then_the_bookkeeping(dx, yaw, axis, monkeypatch):
    """``UR10e.control``'s tick in one call (``ik_kernels.control_tick``) against the same tick
    through ``VelocityLimitedIK.control_step`` (the call made to decline, so the method takes
    that path), on references that saturate the speed and acceleration limits: the states,
    the commanded path, the active set and the statuses (saturated joints, following error)
    bit for bit, and the one-call path really ran."""
    real = ik_kernels.control_tick
    runs, calls = [], {"done": 0}

    def counted(*a):
        r = real(*a)
        calls["done"] += r == 1
        return r

    for fused in (True, False):
        monkeypatch.setattr(ik_kernels, "control_tick", counted if fused else (lambda *a: 0))
        env = gym.make("umiable/PegInHole-UR10e-v0")
        env.reset(seed=1)
        u = env.unwrapped
        e = u.embodiment
        a = step_action(dx, yaw, axis, u.gripper.width(u.data))
        trace, calls["done"] = [], 0  # the reset's settling ticks not counted
        for k in range(2 * 40):
            status = e.control(u.model, u.data, Reference.from_action(e.ee_pose(u.data), a, 0.08), 0.02 * (k % 40))
            e.physics_step(u.model, u.data, 10)
            trace.append((status, u.data.qpos.copy(), u.data.ctrl.copy(), e.q_cmd.copy(), e.v_cmd.copy(),
                          e._tick_start.copy(), e._tick_dq.copy(), None if e.ik._active is None else e.ik._active.copy()))
        runs.append(trace)
        env.close()
        assert calls["done"] == (80 if fused else 0)
    for x, y in zip(*runs):
        assert x[0] == y[0]
        for p, q in zip(x[1:], y[1:]):
            np.testing.assert_array_equal(p, q)
    assert any(s[0]["saturated_joints"] > 0 for s in runs[0])


def test_the_one_call_tick_declines_a_non_finite_command_and_the_step_names_it():
    env = gym.make("umiable/PegInHole-UR10e-v0")
    env.reset(seed=0)
    u = env.unwrapped
    e = u.embodiment
    ref = Reference.from_action(e.ee_pose(u.data), hold_action(), 0.08)
    e.q_cmd = e.q_cmd.copy()
    e.q_cmd[3] = np.nan
    with pytest.raises(ValueError, match="non-finite q"):
        e.control(u.model, u.data, ref, 0.0)


def test_a_span_ends_before_a_tick_it_cannot_run(monkeypatch):
    """The UR10e's span of ticks in one call (``UR10e.tick_runner``) stops before a tick whose
    IK step its kernel declines (here a reference that is not finite from the tick's knot on):
    the ticks before it are the per-tick loop's bit for bit, and the env takes the declined
    tick through ``control``, whose fallback names the input as before."""
    import umiable_bench.env as env_module

    make = Reference.from_action

    def broken(*a, **k):  # grid point 3 (tick 2's target) not finite
        ref = make(*a, **k)
        ref.grid_positions[3] = np.nan
        return ref

    monkeypatch.setattr(env_module.Reference, "from_action", staticmethod(broken))
    states, ticks = [], []
    for spans in (True, False):
        env = gym.make("umiable/PegInHole-UR10e-v0")
        env.reset(seed=3)
        u = env.unwrapped
        u._tick_runner = counted_tick_runner(env, ticks) if spans else None
        a = step_action(0.2, 2.0, 2, u.gripper.width(u.data))
        with pytest.raises(ValueError, match="non-finite p_ref"):
            env.step(a)
        e = u.embodiment
        states.append(np.concatenate([u.data.qpos, u.data.qvel, u.data.ctrl, [u.data.time], e.q_cmd, e.v_cmd,
                                      e._tick_start, e._tick_dq, e._servo_cmd, e.ik._active.ravel()]))
    assert ticks == [2]
    np.testing.assert_array_equal(states[0], states[1])
