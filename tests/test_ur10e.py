"""UR10e: kinematics from the same MJCF, the IK-QP controller, and the exact tracking-cost gradient."""
import gymnasium as gym
import mujoco
import numpy as np
import pytest
import torch

from umiable_bench import geometry as geo
from umiable_bench.embodiments import box_qp, proxsuite_qp
from umiable_bench.embodiments.ur10e.ik import VelocityLimitedIK
from umiable_bench.embodiments.ur10e import cost_kernels, ik_kernels
from umiable_bench.embodiments.ur10e.robot import JOINTS, QD_MAX, QDD_MAX
from umiable_bench.reference import CONTROL_DT, POLICY_DT, Reference
from conftest import SATURATING, hold_action, step_action
from oracles.ur10e_cost import (_IKRollout, ik_tracking_cost, interpolate_waypoints_t, predict_tcp,
                                tracking_cost_from_prediction, ur10e_tracking_cost)
from oracles.ur10e_servo import servo_steps
from oracles import geometry_t as gt


@pytest.fixture(scope="module")
def env():
    e = gym.make("umiable/PegInHole-UR10e-v0")
    e.reset(seed=0)
    return e


@pytest.fixture(scope="module")
def emb(env):
    return env.unwrapped.embodiment


def test_datasheet_limits_and_dh(emb):
    np.testing.assert_allclose(np.rad2deg(QD_MAX), [120, 120, 180, 180, 180, 180])
    assert emb.arm.joint_names == list(JOINTS)
    # the zero pose stretches the arm: reach = |a2| + |a3| along base -x, d1 - d5 up, d4 + d6 + tcp out
    x, R = emb.arm.fk(np.zeros(6))
    np.testing.assert_allclose(x[0], -(0.6127 + 0.57155), atol=1e-9)
    np.testing.assert_allclose(x[2], 0.1807 - 0.11985, atol=1e-9)


def test_pinocchio_tcp_equals_mujoco(env, emb):
    u = env.unwrapped
    m, d = u.model, mujoco.MjData(u.model)
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.uniform(-np.pi, np.pi, 6)
        d.qpos[emb.qadr] = q
        mujoco.mj_kinematics(m, d)
        x, R = emb.arm.fk(q)
        T_pin = emb.T_world_base @ geo.make_pose(x, R)
        T_mj = emb.gripper.tcp_pose(d)
        np.testing.assert_allclose(T_pin, T_mj, atol=1e-9)
        # and the Jacobian against MuJoCo's site Jacobian
        jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_comPos(m, d)
        mujoco.mj_jacSite(m, d, jacp, jacr, emb.gripper.tcp_site)
        _, _, J = emb.arm.fk_jacobian(q[None])
        Rw = emb.T_world_base[:3, :3]
        np.testing.assert_allclose(Rw @ J[0, :3], jacp[:, emb.dadr], atol=1e-9)
        np.testing.assert_allclose(Rw @ J[0, 3:], jacr[:, emb.dadr], atol=1e-9)


def test_jacobian_derivative_against_finite_differences(emb):
    rng = np.random.default_rng(1)
    q = rng.uniform(-2, 2, (8, 6))
    y = rng.normal(size=(8, 6))
    _, _, J = emb.arm.fk_jacobian(q)
    K = np.empty_like(J)
    for b in range(8):
        cost_kernels._jacobian_derivative(J[b], y[b], K[b])
    h = 1e-6
    for j in range(6):
        dq = np.zeros_like(q)
        dq[:, j] = h
        Jp, Jm = emb.arm.fk_jacobian(q + dq)[2], emb.arm.fk_jacobian(q - dq)[2]
        fd = (np.einsum("bij,bj->bi", Jp, y) - np.einsum("bij,bj->bi", Jm, y)) / (2 * h)
        np.testing.assert_allclose(K[:, :, j], fd, atol=1e-8)


# ---------------------------------------------------------------- tracking cost
def _actions(emb, rng, B, speed, rot_speed=0.0, seed_jitter=0.002):
    """Straight-line relative trajectories at ``speed`` m/s (per waypoint 0.1 s)."""
    a = np.zeros((B, 16, 10))
    for b in range(B):
        v = rng.normal(size=3)
        v *= speed / np.linalg.norm(v)
        w = rng.normal(size=3)
        w *= rot_speed / max(np.linalg.norm(w), 1e-12)
        for k in range(16):
            t = (k + 1) * POLICY_DT
            T = geo.make_pose(v * t + rng.normal(0, seed_jitter, 3), geo.so3_exp(w * t))
            a[b, k, :9] = geo.pose_to_vec9(T)
            a[b, k, 9] = 0.04
    return torch.tensor(a, dtype=torch.float64, requires_grad=True)


def _q0_and_T(emb, q0):
    x, R = emb.arm.fk(q0)
    return q0, geo.make_pose(x, R)


def _cost(emb, q0, T_now, A, gradient="exact", solver="active_set", v0=None):
    v0 = np.zeros(6) if v0 is None else v0
    return ik_tracking_cost(emb.ik, q0, v0, T_now, A, POLICY_DT, CONTROL_DT, gradient, solver)


def _tape(emb, q0, T_now, A, v0=None):
    """The 50 Hz rollout's tape for relative actions ``A``."""
    T_ref = torch.as_tensor(T_now) @ gt.vec9_to_pose_t(A.detach()[..., :9])
    p, R = interpolate_waypoints_t(torch.as_tensor(T_now), T_ref, int(round(POLICY_DT / CONTROL_DT)))
    B = A.shape[0]
    v0 = np.zeros((B, 6)) if v0 is None else np.broadcast_to(v0, (B, 6))
    return emb.ik.rollout(np.broadcast_to(q0, (B, 6)), v0, p.numpy(), R.numpy(), CONTROL_DT)[2]


def _fd_check(emb, q0, A, gradient="exact", n_coords=12, seed=0, h=1e-6, solver="active_set", v0=None):
    q0, T_now = _q0_and_T(emb, q0)
    v0 = np.zeros(6) if v0 is None else v0
    cost = _cost(emb, q0, T_now, A, gradient, solver, v0)
    (g,) = torch.autograd.grad(cost.sum(), A)
    rng = np.random.default_rng(seed)
    A0 = A.detach()
    if gradient == "frozen":
        T_ref0 = torch.as_tensor(T_now) @ gt.vec9_to_pose_t(A0[..., :9])
        xs, Rs = predict_tcp(emb.ik, q0, v0, torch.as_tensor(T_now), T_ref0, POLICY_DT, CONTROL_DT)

        def f(Ax):
            T_ref = torch.as_tensor(T_now) @ gt.vec9_to_pose_t(Ax[..., :9])
            return tracking_cost_from_prediction(xs, Rs, T_ref[..., :3, 3], T_ref[..., :3, :3],
                                                 emb.ik.config.cost_rotation_weight)
    else:
        def f(Ax):
            return _cost(emb, q0, T_now, Ax, "exact", solver, v0)
    errs, kinks = [], 0
    active0 = _tape(emb, q0, T_now, A0, v0).active
    while len(errs) < n_coords:
        b, k, j = rng.integers(A.shape[0]), rng.integers(16), rng.integers(9)
        Ap, Am = A0.clone(), A0.clone()
        Ap[b, k, j] += h
        Am[b, k, j] -= h
        # the cost is piecewise smooth: a central difference across a change of active set
        # measures neither side (test_kink_handling_is_consistent covers kinks); skip those
        if not all(np.array_equal(_tape(emb, q0, T_now, X, v0).active[:, b], active0[:, b]) for X in (Ap, Am)):
            kinks += 1
            assert kinks <= n_coords, "nearly every coordinate sits at a kink: the check is void"
            continue
        fd = (f(Ap)[b] - f(Am)[b]).item() / (2 * h)
        # relative, with a floor of 1e-3 of the sample's largest component: rounding noise in a
        # near-zero component is not a wrong gradient (as the UAM's check, tests/test_uam.py)
        gb = g[b, k, j].item()
        errs.append(abs(fd - gb) / max(abs(fd), abs(gb), 1e-3 * g[b].abs().max().item(), 1e-12))
    return cost, g, max(errs)


Q_MID = np.array([-0.2, -0.9, 1.7, 0.8, 1.57, -1.6])


def test_exact_gradient_slow_trajectories(emb):
    A = _actions(emb, np.random.default_rng(3), 4, speed=0.1, rot_speed=0.2)
    # h = 1e-5: at 1e-6 the cost's rounding noise over the step reads 1.7e-5 (measured), 2e-6 at 1e-5
    cost, g, err = _fd_check(emb, Q_MID, A, n_coords=24, h=1e-5)
    assert err < 1e-4


def test_exact_gradient_saturating_velocity_limits(emb):
    A = _actions(emb, np.random.default_rng(4), 4, speed=1.5, rot_speed=3.0)
    q0, T_now = _q0_and_T(emb, Q_MID)
    tape = _tape(emb, q0, T_now, A)
    assert tape.active_fraction > 0.1  # the speed limits really bind
    assert tape.accel_bound_active.any()  # and so do the acceleration limits
    # h = 1e-5: at this cost's size (80 QP solves at 1e-12) a smaller step is rounding noise
    cost, g, err = _fd_check(emb, Q_MID, A, n_coords=24, seed=1, h=1e-5)
    assert err < 1e-4


def test_exact_gradient_from_a_moving_arm(emb):
    """From a nonzero joint velocity the first steps sit on acceleration bounds that carry the
    initial motion; the gradient through the chain of those bounds is exact too."""
    A = _actions(emb, np.random.default_rng(11), 3, speed=0.8, rot_speed=1.5)
    v0 = np.array([-1.5, 1.2, -2.0, 2.5, -2.5, 2.8])
    q0, T_now = _q0_and_T(emb, Q_MID)
    tape = _tape(emb, q0, T_now, A, v0)
    assert tape.accel_bound_active[:3].all(axis=-1).any()  # braking: every joint on its bound
    cost, g, err = _fd_check(emb, Q_MID, A, n_coords=24, seed=3, v0=v0, h=1e-5)
    assert err < 1e-4


def test_exact_gradient_at_joint_limits(emb):
    # the elbow is 0.05 rad from its +pi limit and the trajectory pushes it there
    q0 = np.array([-0.2, -1.2, np.pi - 0.05, 0.8, 1.57, -1.6])
    _, _, J = emb.arm.fk_jacobian(q0[None])
    A = _actions(emb, np.random.default_rng(5), 4, speed=0.3)
    # steer the first rollout step's joint velocity toward the limit: move along J[:, elbow]
    v = J[0, :3, 2] / np.linalg.norm(J[0, :3, 2])
    with torch.no_grad():
        for k in range(16):
            A[:, k, :3] = torch.as_tensor(v * 0.4 * (k + 1) * POLICY_DT)
    tape = _tape(emb, *_q0_and_T(emb, q0), A)
    at_limit = (tape.limit_hi & (tape.active == 1)).any()
    assert at_limit, "the test trajectory must hit the elbow limit"
    cost, g, err = _fd_check(emb, q0, A, n_coords=24, seed=2)
    assert err < 1e-4


def test_kink_handling_is_consistent(emb):
    """Across a change of active set the cost stays continuous and the returned gradient is the
    derivative of the piece the point lies in (the one-sided difference on its own side)."""
    q0, T_now = _q0_and_T(emb, Q_MID)
    base = _actions(emb, np.random.default_rng(6), 1, speed=0.2).detach()
    direction = torch.zeros_like(base)
    direction[0, :, 0] = torch.arange(1, 17, dtype=torch.float64) * 0.1  # speed up along x

    def tape_at(s):
        return _tape(emb, q0, T_now, base + s * direction).active.copy()

    lo_s, hi_s = 0.0, 3.0
    assert not np.array_equal(tape_at(lo_s), tape_at(hi_s)), "the scan must cross a kink"
    for _ in range(40):  # bisect to the first change of active set
        mid = 0.5 * (lo_s + hi_s)
        if np.array_equal(tape_at(mid), tape_at(lo_s)):
            lo_s = mid
        else:
            hi_s = mid
    f = lambda s: _cost(emb, q0, T_now, base + s * direction)[0].item()  # noqa: E731

    def directional(s):
        A = (base + s * direction).requires_grad_(True)
        c = _cost(emb, q0, T_now, A)
        (g,) = torch.autograd.grad(c.sum(), A)
        return float((g * direction).sum())

    assert abs(f(hi_s) - f(lo_s)) < 1e-6  # continuous across the kink
    h = 1e-7
    left, right = lo_s - 1e-5, hi_s + 1e-5
    fd_left = (f(left) - f(left - h)) / h
    fd_right = (f(right + h) - f(right)) / h
    assert abs(directional(left) - fd_left) <= 1e-4 * max(1.0, abs(fd_left))
    assert abs(directional(right) - fd_right) <= 1e-4 * max(1.0, abs(fd_right))


def test_frozen_gradient_is_what_it_claims(emb):
    A = _actions(emb, np.random.default_rng(7), 3, speed=1.0, rot_speed=1.0)
    cost, g, err = _fd_check(emb, Q_MID, A, gradient="frozen", n_coords=18, h=1e-5)
    assert err < 1e-6


def test_proxsuite_and_active_set_rollouts_agree(emb):
    A = _actions(emb, np.random.default_rng(8), 3, speed=1.2, rot_speed=2.0)
    q0, T_now = _q0_and_T(emb, Q_MID)
    c1 = _cost(emb, q0, T_now, A, solver="active_set")
    (g1,) = torch.autograd.grad(c1.sum(), A)
    c2 = _cost(emb, q0, T_now, A, solver="proxsuite")
    (g2,) = torch.autograd.grad(c2.sum(), A)
    torch.testing.assert_close(c1, c2, atol=1e-12, rtol=1e-10)
    torch.testing.assert_close(g1, g2, atol=1e-9, rtol=1e-7)


def test_the_compiled_rollout_is_the_step_by_step_rollout(emb, monkeypatch):
    """``ik_kernels.rollout`` (the whole forward pass in one call) against the rollout step by
    step with ProxSuite's guesses (``solver="proxsuite"``): with the same compiled kinematics,
    bit for bit (tape and prediction); with Pinocchio's, the same active sets and the same
    trajectory to rounding."""
    A = _actions(emb, np.random.default_rng(9), 4, speed=1.2, rot_speed=2.0)
    q0, T_now = _q0_and_T(emb, Q_MID)
    T_ref = torch.as_tensor(T_now) @ gt.vec9_to_pose_t(A.detach()[..., :9])
    p, R = (x.numpy() for x in interpolate_waypoints_t(torch.as_tensor(T_now), T_ref, 5))
    q0b, v0b = np.broadcast_to(q0, (4, 6)), np.broadcast_to(np.linspace(-0.3, 0.3, 6), (4, 6))
    ik = emb.ik
    fast = ik.rollout(q0b, v0b, p, R, CONTROL_DT)
    loop = ik.rollout(q0b, v0b, p, R, CONTROL_DT, solver="proxsuite")
    monkeypatch.setattr(ik, "_fk_jacobian", ik.arm.fk_jacobian)
    pin_loop = ik.rollout(q0b, v0b, p, R, CONTROL_DT, solver="proxsuite")
    assert fast[2].active_fraction > 0.05  # bounds were hit
    for a, b in zip(fast[:2], loop[:2]):
        np.testing.assert_array_equal(a, b)
    for f in ("H", "J", "e", "phi", "dq", "active", "kind_lo", "kind_hi", "J_next", "R_next", "ok"):
        np.testing.assert_array_equal(getattr(fast[2], f), getattr(loop[2], f), err_msg=f)
    np.testing.assert_array_equal(fast[2].active, pin_loop[2].active)
    for a, b in zip(fast[:2], pin_loop[:2]):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)


@pytest.mark.parametrize("gradient", ["exact", "frozen"])
def test_the_numpy_cost_and_gradient_are_autograds(gradient):
    """``tracking_cost_grad`` (the cost and its chain rule compiled, slerp's pull-back written
    out) against its torch twin's autograd (``tests/oracles/ur10e_cost.py``: torch's slerp,
    the rollout's own reverse pass), from a moving arm, on slow, fast and turning
    actions (speed and acceleration bounds active), with a degenerate (unnormalised, skewed)
    rot6d: the cost to 1e-10 and the gradient to 1e-8 of its largest entry."""
    env = gym.make("umiable/PegInHole-UR10e-v0")
    env.reset(seed=3)
    u = env.unwrapped
    env.step(step_action(0.3, 0.6, 2, u.gripper.width(u.data)))  # a moving arm: v_cmd != 0
    assert np.abs(u.embodiment.v_cmd).max() > 0.05
    rng = np.random.default_rng(11)
    for speed, rot_speed in ((0.05, 0.1), (0.55, 0.5), (0.3, 2.5), (0.0, 0.0)):
        A = _actions(u.embodiment, rng, 3, speed=speed, rot_speed=rot_speed)
        a = A.detach().numpy().copy()
        a[0, :, 3:6] *= 1.7  # rot6d columns neither unit nor orthogonal
        a[0, :, 6:9] += 0.2 * a[0, :, 3:6]
        A = torch.tensor(a, requires_grad=True)
        cost = ur10e_tracking_cost(u.embodiment, u.model, u.data, A, gradient=gradient)
        (g,) = torch.autograd.grad(cost.sum(), A)
        c2, g2 = u.tracking_cost_grad(a, gradient=gradient)
        np.testing.assert_allclose(c2, cost.detach().numpy(), rtol=1e-10, atol=1e-14)
        assert np.abs(g2 - g.numpy()).max() <= 1e-8 * np.abs(g.numpy()).max() + 1e-15, (speed, rot_speed)
        np.testing.assert_allclose(g2[..., 9], 0.0, rtol=0, atol=1e-300)  # the width is not guided


def test_followable_trajectory_costs_nothing_and_unreachable_costs_more(env, emb):
    u = env.unwrapped
    A = _actions(emb, np.random.default_rng(9), 2, speed=0.05, seed_jitter=0.0)
    cost = u.tracking_cost(A)
    assert cost.shape == (2,) and torch.all(cost < 1e-6)
    far = A.detach().clone()
    far[:, 8:, 0] += 0.9  # 0.9 m away within 0.8 s: beyond the UR10e's speed and reach
    assert torch.all(u.tracking_cost(far) > 1.0)


def test_tracking_cost_of_the_env_is_differentiable_in_float32(env):
    A = _actions(env.unwrapped.embodiment, np.random.default_rng(10), 2, speed=0.5).detach().float()
    A.requires_grad_(True)
    cost = env.unwrapped.tracking_cost(A)
    (g,) = torch.autograd.grad(cost.sum(), A)
    assert cost.dtype == torch.float32 and g.dtype == torch.float32 and torch.isfinite(g).all()
    with pytest.raises(ValueError, match="gradient mode 'implicit'"):
        env.unwrapped.tracking_cost(A, gradient="implicit")


# ---------------------------------------------------------------- the 50 Hz tick and the servos
@pytest.mark.parametrize("dx,yaw,axis", SATURATING[:2])
def test_the_ik_step_with_proxsuite_is_the_default_step(dx, yaw, axis, monkeypatch):
    """The 50 Hz IK step from the last tick's active set (the default, one compiled call) and
    with ProxSuite's solution as the guess (the library's solver, chosen), polished to the
    exact solution: the same steps bit for bit on references that saturate the speed and
    acceleration limits (the QP is strictly convex: one solution, one active set)."""
    runs = {}
    for solver in ("active_set", "proxsuite"):
        if solver == "proxsuite":
            monkeypatch.setattr(ik_kernels, "control_tick", lambda *a: 0)  # the one-call tick declines
            step = VelocityLimitedIK.control_step
            monkeypatch.setattr(VelocityLimitedIK, "control_step",
                                lambda self, q, v, p, R, dt, warm_start: step(self, q, v, p, R, dt, "proxsuite"))
        env = gym.make("umiable/PegInHole-UR10e-v0")
        env.reset(seed=1)
        u = env.unwrapped
        a = step_action(dx, yaw, axis, u.gripper.width(u.data))
        qs, sat = [], 0
        for _ in range(3):
            *_, info = env.step(a)
            qs.append(np.concatenate([u.data.qpos, u.data.qvel, u.data.ctrl, u.embodiment.q_cmd]))
            sat = max(sat, info["controller"]["saturated_joints"])
        runs[solver] = np.array(qs), sat
    (q1, s1), (q0, s0) = runs["active_set"], runs["proxsuite"]
    assert s1 == s0 and s1 > 0  # bounds were active
    np.testing.assert_array_equal(q1, q0)


@pytest.mark.parametrize("dx,yaw,axis", SATURATING[:2])
def test_the_servo_loop_is_its_numpy_twin(dx, yaw, axis):
    """The 500 Hz servo loop (``servo_kernels.servo``, ``speed_monitor``) against its numpy twin
    (``tests/oracles/ur10e_servo.py``), on references that saturate the speed and
    acceleration limits and on a protective stop: the same trajectory to 1e-12 and the same
    stop."""
    runs = []
    for twin in (False, True):
        env = gym.make("umiable/PegInHole-UR10e-v0")
        env.reset(seed=1)
        u = env.unwrapped
        if twin:
            u.embodiment.physics_step = lambda m, d, n, arm=u.embodiment: servo_steps(arm, m, d, n)
        a = step_action(dx, yaw, axis, u.gripper.width(u.data))
        qs = []
        for _ in range(2):
            env.step(a)
            qs.append(np.concatenate([u.data.qpos, u.data.qvel, u.data.ctrl, [u.data.time]]))
        u.data.qvel[u.embodiment.dadr[2]] = 1.05 * QD_MAX[2]  # the elbow flung: a protective stop
        _, _, terminated, _, info = env.step(a)
        qs.append(np.concatenate([u.data.qpos, u.data.qvel, u.data.ctrl, [u.data.time]]))
        runs.append((np.array(qs), terminated, info.get("failure")))
    (q1, t1, f1), (q0, t0, f0) = runs
    assert t1 and t0 and f1 == f0 and f1.startswith("protective stop: ")
    assert np.abs(q1 - q0).max() <= 1e-12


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


# ---------------------------------------------------------------- controller faults
def test_unreachable_and_singular_references_do_not_crash(emb):
    q_stretched = np.zeros(6)  # elbow straight: singular
    dq, status = emb.ik.control_step(q_stretched, np.zeros(6), np.array([5.0, 5.0, 5.0]), np.eye(3), 0.02)
    assert status["status"] == "ok" and np.all(np.isfinite(dq))
    assert np.all(np.abs(dq) <= QDD_MAX * 0.02 ** 2 + 1e-12)  # from rest: one tick of acceleration
    with pytest.raises(ValueError, match="non-finite p_ref"):
        emb.ik.control_step(Q_MID, np.zeros(6), np.array([np.nan, 0, 0]), np.eye(3), 0.02)
    with pytest.raises(ValueError, match="non-finite v"):
        emb.ik.control_step(Q_MID, np.full(6, np.nan), np.zeros(3), np.eye(3), 0.02)


def test_solver_failure_holds_the_joints(monkeypatch):
    env = gym.make("umiable/PegInHole-UR10e-v0")
    env.reset(seed=0)
    u = env.unwrapped
    q_before = u.embodiment.joint_positions(u.data)

    def failing(self, H, g, lo, hi, slots=None):
        return np.full((H.shape[0], H.shape[1]), np.nan), np.zeros(H.shape[0], dtype=bool)

    exact, exact_tick = ik_kernels.control_qp, ik_kernels.control_tick

    def unsettled(*a):  # the exact solver does not settle from the last active set
        exact(*a)
        return False

    def unsettled_tick(*a):  # nor in the one-call tick (UR10e.control), which then declines
        exact_tick(*a)
        return 0

    monkeypatch.setattr(proxsuite_qp.ProxsuiteBoxQP, "solve_raw", failing)
    monkeypatch.setattr(ik_kernels, "control_qp", unsettled)
    monkeypatch.setattr(ik_kernels, "control_tick", unsettled_tick)
    a = hold_action(0.0)
    a[:, 0] = np.linspace(0.02, 0.3, 16)
    _, _, terminated, truncated, info = env.step(a)
    assert info["controller"]["status"] == "qp_failed_hold"
    assert info["controller"]["non_ok_ticks"] == info["controller"]["ticks"]
    assert not terminated and "failure" not in info
    np.testing.assert_allclose(u.embodiment.joint_positions(u.data), q_before, atol=2e-3)


def test_ur10e_follows_a_slow_motion(env):
    u = env.unwrapped
    env.reset(seed=1)
    a = hold_action(0.0)
    a[:, 1] = np.linspace(0.01, 0.16, 16)  # 0.1 m/s sideways
    _, _, _, _, info = env.step(a)
    assert info["tracking_error"] < 2e-3 and info["controller"]["status"] == "ok"


# ---------------------------------------------------------------- the plant obeys the datasheet
def _watch_speeds(emb):
    """Record |qd| / qd_max after every physics step of the embodiment."""
    ratios = []
    step = type(emb).physics_step

    def watched(model, data, nstep):
        for _ in range(nstep):
            step(emb, model, data, 1)
            ratios.append(np.abs(data.qvel[emb.dadr]) / QD_MAX)
    emb.physics_step = watched
    return ratios


@pytest.mark.parametrize("dx,yaw,axis", SATURATING)
def test_saturating_references_keep_datasheet_speeds_and_the_predicted_path(dx, yaw, axis):
    """The plant never exceeds 1.02 x a datasheet speed, and the tcp ``tracking_cost`` predicts
    at each executed waypoint is the simulated one to 1 cm (measured: <= 4.4 mm)."""
    env = gym.make("umiable/PegInHole-UR10e-v0")
    env.reset(seed=0)
    u = env.unwrapped
    emb, d = u.embodiment, u.data
    a = step_action(dx, yaw, axis, u.gripper.width(d))
    T_now = emb.T_base_world @ emb.ee_pose(d)
    T_ref = torch.as_tensor(T_now) @ gt.vec9_to_pose_t(torch.as_tensor(a[None, :, :9]))
    xs, _ = predict_tcp(emb.ik, emb.q_cmd, emb.v_cmd, torch.as_tensor(T_now), T_ref, POLICY_DT, CONTROL_DT)
    ratios = _watch_speeds(emb)
    tcp = []
    ctrl = emb.control

    def recording(model, data, ref, t):
        if t > 0 and abs(t / POLICY_DT - round(t / POLICY_DT)) < 1e-9:
            tcp.append((emb.T_base_world @ emb.ee_pose(data))[:3, 3])
        return ctrl(model, data, ref, t)
    emb.control = recording
    _, _, terminated, _, info = env.step(a)
    tcp.append((emb.T_base_world @ emb.ee_pose(d))[:3, 3])
    assert "failure" not in info and not terminated
    ratios = np.array(ratios)
    assert (ratios.max(axis=0) > 0.98).any(), "the reference must drive a joint to its speed limit"
    assert ratios.max() <= 1.02
    err = np.linalg.norm(np.array(tcp) - xs[0, :8].numpy(), axis=1)
    assert err.max() < 0.01, err


@pytest.mark.parametrize("task", ["OpenAndRetrieve", "PegInHole", "RotateValve", "PickAndPlace"])
def test_demonstration_replays_keep_datasheet_speeds(task):
    from umiable_bench.tasks.demonstrator import run_demo

    env = gym.make(f"umiable/{task}-UR10e-v0")
    for seed in (0, 1):
        env.reset(seed=seed)
        ratios = _watch_speeds(env.unwrapped.embodiment)
        run_demo(env, seed, record=False)
        assert len(ratios) > 1000 and np.max(ratios) <= 1.02, (seed, np.max(ratios))


def test_a_joint_driven_past_its_speed_is_a_protective_stop(env):
    env.reset(seed=0)
    u = env.unwrapped
    u.data.qvel[u.embodiment.dadr[3]] = 1.1 * QD_MAX[3]  # as if the scene flung wrist_1
    _, _, terminated, truncated, info = env.step(hold_action(u.gripper.width(u.data)))
    assert terminated and not truncated and not info["success"]
    assert info["failure"].startswith("protective stop: wrist_1 driven to")
    env.reset(seed=0)  # a new episode starts without the stop
    _, _, terminated, _, info = env.step(hold_action(u.gripper.width(u.data)))
    assert not terminated and "failure" not in info
