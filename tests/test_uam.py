"""UAM and UAMDisturbed: the model, the whole-body MPC, its exact tracking-cost gradient and
the calibrated disturbance."""
from types import SimpleNamespace

import gymnasium as gym
import mujoco
import numpy as np
import pytest
import torch

from umiable_bench import geometry as geo
from umiable_bench.embodiments import box_qp
from umiable_bench.embodiments.uam import robot as uam_module
from umiable_bench.embodiments.uam import UAMDisturbed
from umiable_bench.embodiments.uam.model import State, cross
from conftest import hold_action, line_actions
from oracles.uam_cost import uam_tracking_cost


@pytest.fixture(scope="module")
def env():
    e = gym.make("umiable/PegInHole-UAM-v0")
    e.reset(seed=0)
    return e


def _hold_world_pose(env, steps, record_from=2):
    """Hold the tcp at its start pose (absolute) for ``steps`` env steps; tracking errors."""
    u = env.unwrapped
    T0 = u.embodiment.ee_pose(u.data)
    a = hold_action(u.gripper.width(u.data))
    errs = []
    for k in range(steps):
        a[:, :9] = geo.pose_to_vec9(geo.relative_pose(u.embodiment.ee_pose(u.data), T0))
        _, _, term, trunc, info = env.step(a)
        assert "failure" not in info, info.get("failure")
        if k >= record_from:
            errs.append(np.linalg.norm(u.embodiment.ee_pose(u.data)[:3, 3] - T0[:3, 3]))
    return np.array(errs)


def test_robot_as_specified(env):
    u = env.unwrapped
    m = u.model
    e = u.embodiment
    assert 5.5 <= e.dyn.mass <= 6.5
    lim = m.actuator_ctrlrange[e.act_wrench]
    np.testing.assert_allclose(lim[:3], [[-120, 120]] * 3)
    np.testing.assert_allclose(lim[3:], [[-20, 20]] * 3)
    rng = np.rad2deg(np.array([m.jnt_range[m.actuator_trnid[a, 0]] for a in e.act_arm]))
    np.testing.assert_allclose(rng, [[0, 130], [0, 130], [0, 150], [-360, 360]], atol=1e-4)
    assert m.opt.gravity[2] == pytest.approx(-9.81)


def test_pinocchio_tcp_equals_mujoco(env):
    u = env.unwrapped
    e = u.embodiment
    m, d = u.model, mujoco.MjData(u.model)
    rng = np.random.default_rng(0)
    for _ in range(10):
        th = rng.uniform(e.theta_lo, e.theta_hi)
        R = geo.random_rotation(rng)
        p = rng.uniform(-1, 1, 3) + [0, 0, 1.5]
        d.qpos[e.base_qadr:e.base_qadr + 3] = p
        d.qpos[e.base_qadr + 3:e.base_qadr + 7] = geo.mat_to_quat(R)
        d.qpos[e.arm_qadr] = th
        mujoco.mj_kinematics(m, d)
        a, R_a = e.arm.fk(th)
        np.testing.assert_allclose(geo.make_pose(p + R @ a, R @ R_a), e.gripper.tcp_pose(d), atol=1e-9)


def test_model_hovers_with_the_hover_wrench(env):
    e = env.unwrapped.embodiment
    e.dyn.set_configuration(e.theta_ref)
    x = State(np.zeros((1, 3)), np.eye(3)[None], np.zeros((1, 3)), np.zeros((1, 3)), e.theta_ref[None],
              e.dyn.hover_wrench(np.eye(3)[None]))
    u = np.concatenate([e.dyn.hover_wrench(x.R)[0], e.theta_ref])[None]
    x1 = e.dyn.step(x, u, 0.1)
    assert np.abs(x1.minus(x)).max() < 1e-12
    # and the model's mass matches MuJoCo's
    assert e.dyn.mass == pytest.approx(env.unwrapped.model.body_subtreemass[e.base_body], rel=1e-9)


def test_model_free_fall_and_linearisation(env):
    """With no wrench, the model's centre of mass falls as 1/2 g t^2 without turning (gravity
    acts at the centre of mass, not at the base origin), and the linearisation predicts a
    small perturbation's step to first order."""
    u_env = env.unwrapped
    e = u_env.embodiment
    e.dyn.set_configuration(e.theta_ref)
    R0 = geo.so3_exp(np.array([[0.1, -0.2, 0.3]]))
    x = State(np.zeros((1, 3)), R0, np.zeros((1, 3)), np.zeros((1, 3)), e.theta_ref[None], np.zeros((1, 6)))
    u = np.concatenate([np.zeros(6), e.theta_ref])[None]
    x1 = e.dyn.step(x, u, 0.1)
    np.testing.assert_allclose(x1.R[0], R0[0], atol=1e-12)
    com0, com1 = R0[0] @ e.dyn.com, x1.p[0] + x1.R[0] @ e.dyn.com
    np.testing.assert_allclose(com1 - com0, [0, 0, -0.5 * 9.81 * 0.01], atol=1e-12)
    A, B, c, nom = e.dyn.linearize(x, u, 0.05)
    dx = np.random.default_rng(0).normal(size=(1, 22)) * 1e-5
    x_p = e.dyn.step(x.retract(dx), u, 0.05)
    np.testing.assert_allclose(x_p.minus(nom)[0], A @ dx[0], atol=1e-8)


def test_the_locked_inertia_is_pinocchio_s_crba_block(env):
    """``UAMDynamics.set_configuration`` (the compiled symmetrisation and centre of mass)
    against the numpy steps it replaced, at random arm angles, bit for bit: a compiled inverse
    (Cholesky, 1e-16 from LAPACK's) changed all of 48 published UAM episodes, as the model's
    forward differences make 1e-9 of its last bits."""
    import pinocchio as pin

    dyn = env.unwrapped.embodiment.dyn
    rng = np.random.default_rng(5)
    e = env.unwrapped.embodiment
    try:
        for _ in range(5):
            th = rng.uniform(e.theta_lo, e.theta_hi)
            dyn.set_configuration(th)
            q = pin.neutral(dyn.model)
            q[dyn.arm_idx_q] = th
            Y = np.array(pin.crba(dyn.model, dyn.data, q)[:6, :6])
            Y = 0.5 * (Y + Y.T)
            np.testing.assert_array_equal(dyn.Y, Y)
            assert dyn.mass == Y[0, 0]
            S = Y[3:, :3] / Y[0, 0]
            np.testing.assert_array_equal(dyn.com, [S[2, 1], S[0, 2], S[1, 0]])
            np.testing.assert_array_equal(dyn.Y_inv, np.linalg.inv(Y))
    finally:
        dyn.set_configuration(e.theta_ref)


def test_row_cross_product_matches_numpy():
    a, b = np.random.default_rng(1).normal(size=(2, 32, 3))
    np.testing.assert_allclose(cross(a, b), np.cross(a, b), atol=1e-12)


def test_model_predicts_the_simulated_uam_open_loop(env):
    """The MPC's model against MuJoCo for 0.2 s of a wrench step from hover (arm servos
    holding): the rotor lag, the rigid body and the centre of mass agree closely; what is
    left is the arm's flex under its servos, which the model does not have."""
    u_env = env.unwrapped
    e, m, d = u_env.embodiment, u_env.model, u_env.data
    env.reset(seed=0)
    x = e.measured_state(d)
    e.dyn.set_configuration(x.th[0])
    cmd = np.concatenate([e.dyn.hover_wrench(x.R)[0], x.th[0]])
    cmd[0] += 10.0
    cmd[4] += 1.0
    d.ctrl[e.act_wrench], d.ctrl[e.act_arm] = cmd[:6], cmd[6:]
    xm = x
    for k in range(10):
        mujoco.mj_step(m, d, 10)
        xm = e.dyn.step(xm, cmd[None], 0.02)
        if k == 0:  # after 20 ms the rotors have given about half the step (tau = 30 ms)
            rise = e.measured_state(d).f[0, 0] - x.f[0, 0]
            assert 4.0 < rise < 6.0, rise
    err = e.measured_state(d).minus(xm)[0]
    moved = e.measured_state(d).minus(x)[0]
    assert np.linalg.norm(moved[0:3]) > 0.02  # the step really moved it
    # measured: 1.6 mm of a 3.5 cm move, 7 mrad of a 72 mrad pitch
    assert np.linalg.norm(err[0:3]) < 0.08 * np.linalg.norm(moved[0:3])
    assert np.linalg.norm(err[3:6]) < 0.15 * np.linalg.norm(moved[3:6])
    assert np.abs(err[16:22]).max() < 0.1  # rotor wrench, N and N m (MuJoCo's filter is Euler)


def test_the_model_turns_the_airframe_as_the_arm_moves(env):
    """The arm's motion against MuJoCo for 0.2 s from hover (the hover wrench held, the
    shoulder and elbow commanded 0.3 and 0.2 rad on): the whole UAM's momentum is conserved,
    so the airframe pitches against the arm (about 130 mrad); the model predicts that within
    a few mrad (measured 2.4), and a model without the arm's momentum coupling misses most
    of it."""
    from umiable_bench.embodiments.uam import model_kernels as kern

    u_env = env.unwrapped
    e, m, d = u_env.embodiment, u_env.model, u_env.data
    env.reset(seed=0)
    x = e.measured_state(d)
    cmd = np.concatenate([e.dyn.hover_wrench(x.R)[0], x.th[0]])
    cmd[6:8] += [0.3, 0.2]
    d.ctrl[e.act_wrench], d.ctrl[e.act_arm] = cmd[:6], cmd[6:]
    dyn = e.dyn.kernel_params()
    uncoupled = dyn._replace(coupling=np.zeros_like(dyn.coupling))
    s, s0 = x.flat(), x.flat()
    for _ in range(10):
        mujoco.mj_step(m, d, 10)
        for params, state in ((dyn, s), (uncoupled, s0)):
            out = np.empty_like(state)
            kern.rk4_batch(state, np.ascontiguousarray(cmd[None]), 0.02, e.dyn.substeps(0.02), params, out)
            state[:] = out
    plant = e.measured_state(d)
    turned = np.linalg.norm(plant.minus(x)[0, 3:6])
    assert turned > 0.08, turned  # the arm's reaction really pitched the airframe
    assert np.linalg.norm(plant.minus(State.from_flat(s))[0, 3:6]) < 0.1 * turned
    assert np.linalg.norm(plant.minus(State.from_flat(s0))[0, 3:6]) > 0.5 * turned
    np.testing.assert_allclose(State.from_flat(s).th, plant.th, atol=0.01)


def _hold(env, steps):
    hold = np.zeros((16, 10))
    hold[:, 3] = hold[:, 7] = 1.0
    for _ in range(steps):
        env.step(hold)
    return hold


def test_the_observer_finds_a_force_on_the_base():
    """A constant force on the base, which the MPC's model lacks: within 0.8 s the robot's
    estimate, from its own state history, is the force in the body frame to within 1 N
    (measured: 0.1-0.5 N off a 12 N push); before it, the estimate is the carried peg's
    weight (0.49 N down, its moment about the base)."""
    env = gym.make("umiable/PegInHole-UAM-v0")
    env.reset(seed=0)
    u = env.unwrapped
    e, d = u.embodiment, u.data
    at_reset = e.wrench_estimate
    hold = _hold(env, 2)
    before = e.wrench_estimate
    assert abs(before[2] + 0.49) < 0.1 and np.abs(before[[0, 1, 3, 5]]).max() < 0.05, before
    F = np.array([10.0, -5.0, 3.0])
    d.xfrc_applied[e.base_body, :3] = F
    env.step(hold)
    R = e.measured_state(d).R[0]
    np.testing.assert_allclose(e.wrench_estimate[:3] - before[:3], R.T @ F, atol=1.0)
    env.reset(seed=0)
    np.testing.assert_array_equal(e.wrench_estimate, at_reset)  # a reset forgets the push


def test_the_cost_sees_the_closed_loop_give_way_to_the_estimated_wrench():
    """The cost's shift for an estimated wrench (``mpc_kernels.wrench_sag``: the tick's
    feedback, linearised) against MuJoCo: the same hold step from copies of one state, one
    with a force on the base and the robot's estimate told of it, one without. The tcp's
    displacement at the step's 8 waypoints agrees within 40% of the largest (measured: 5.1 of
    19.5 mm for a mixed push, 11.6 of 37.0 mm for a vertical one, which the linearisation
    overstates); with no estimate there is no shift."""
    import copy

    env = gym.make("umiable/PegInHole-UAM-v0")
    env.reset(seed=0)
    hold = _hold(env, 2)
    e0 = env.unwrapped.embodiment
    e0.observer.estimate[:] = 0.0
    e0._cost_cache = None
    assert not np.any(e0._cost_terms(env.unwrapped.data)["sag"])
    for F in (np.array([10.0, -5.0, 3.0]), np.array([0.0, 0.0, -15.0])):
        base, pushed = copy.deepcopy(env), copy.deepcopy(env)
        pe = pushed.unwrapped.embodiment
        R = pe.measured_state(pushed.unwrapped.data).R[0]
        pe.observer.estimate = np.concatenate([R.T @ F, np.zeros(3)])
        sag = pe._cost_terms(pushed.unwrapped.data)["sag"][:8, :3]
        pushed.unwrapped.data.xfrc_applied[pe.base_body, :3] = F
        tcp = []
        for e in (base, pushed):
            e.unwrapped.record_frames = True
            info = e.step(hold)[-1]
            tcp.append(np.array([f["ee_pose_world"][:3, 3] for f in info["frames"]]))
        moved = tcp[1] - tcp[0]
        scale = np.linalg.norm(moved, axis=1).max()
        assert scale > 0.01, scale
        assert np.linalg.norm(sag - moved, axis=1).max() < 0.4 * scale, (sag, moved)


def test_a_cost_knot_spacing_off_the_control_tick_is_refused():
    from umiable_bench.embodiments.uam.mpc import MPCConfig
    from umiable_bench.embodiments.uam.robot import UAM

    with pytest.raises(ValueError, match="cost_config.dt must be a multiple of the 0.02 s control tick.*got 0.05"):
        UAM(cost_config=MPCConfig(horizon=16, dt=0.05))


def test_hover_holds_position():
    env = gym.make("umiable/PickAndPlace-UAM-v0")
    env.reset(seed=3)
    errs = _hold_world_pose(env, 6)
    assert errs.max() < 5e-3, errs


def test_slow_trajectory_is_tracked_within_a_centimetre(env):
    env.reset(seed=1)
    a = hold_action(0.0)
    a[:, 1] = np.arange(1, 17) * 0.1 * 0.1  # 0.1 m/s sideways
    for _ in range(3):
        _, _, _, _, info = env.step(a)
        assert info["tracking_error_max"] < 0.01 and info["controller"]["status"] == "ok"


# ---------------------------------------------------------------- tracking cost
# Every reference stays within the action space's +-1 m (per coordinate), as tracking_cost
# requires; what saturates the wrench limits there is acceleration, not distance.
def _ramps(rng, B, speed, reach=0.9, rot=0.3):
    """Runs at ``speed`` m/s in a random direction until the farthest coordinate is ``reach``
    m away, then holds (the rotation turns for 0.4 s): fast starts that need more thrust than
    the rotors have."""
    a = np.zeros((B, 16, 10))
    for b in range(B):
        v = rng.normal(size=3)
        v /= np.abs(v).max()
        w = rng.normal(size=3) * rot
        for k in range(16):
            t = 0.1 * (k + 1)
            a[b, k, :9] = geo.pose_to_vec9(geo.make_pose(v * min(speed * t, reach) + rng.normal(0, 0.003, 3),
                                                         geo.so3_exp(w * min(t, 0.4))))
    assert np.abs(a[..., :3]).max() < 1.0
    return torch.tensor(a, dtype=torch.float64, requires_grad=True)


def _vertical(velocities, reach=0.9):
    """One reference per vertical velocity (m/s, positive up): move at it until ``reach`` m
    away, then hold (the tcp's z axis points down)."""
    A = torch.tensor(hold_action(0.0))[None].repeat(len(velocities), 1, 1)
    t = torch.arange(1, 17, dtype=torch.float64) * 0.1
    for i, v in enumerate(velocities):
        A[i, :, 2] = -np.sign(v) * torch.clamp(t * abs(v), max=reach)
    return A


def _watch_qp(monkeypatch):
    """Record what every tracking-cost QP solve sees (``UAM.tracking_cost_grad``'s batch, one
    Hessian and box shared by its rows): ``g (B, n)``, ``H``, ``lo``, ``hi`` and the solution."""
    seen = []
    real = uam_module.solve_box_qp

    def spy(H, g, lo, hi, guess=None, factor=None):
        sol = real(H, g, lo, hi, guess, factor)
        seen.append(dict(g=g.copy(), H=H[0], lo=lo[0], hi=hi[0], sol=sol))
        return sol

    monkeypatch.setattr(uam_module, "solve_box_qp", spy)
    return seen


def _binding_wrench(qp):
    """``(B, blocks)`` how many force and torque inputs sit on a limit that binds: active, at
    the limit, and with a multiplier of the side that holds it there (not zero)."""
    sol = qp["sol"]
    B, n = sol.x.shape
    lo, hi = np.broadcast_to(qp["lo"], (B, n)), np.broadcast_to(qp["hi"], (B, n))
    mult = np.einsum("ij,bj->bi", qp["H"], sol.x) + qp["g"]  # lower minus upper multiplier
    at_lo = (sol.active == box_qp.LOWER) & (sol.x == lo) & (mult > 1e-9)
    at_hi = (sol.active == box_qp.UPPER) & (sol.x == hi) & (mult < -1e-9)
    return ((at_lo | at_hi).reshape(B, -1, 10)[..., :6]).sum(axis=-1)


# Central differences of the cost, step FD_STEP. The cost is a smooth function of the
# reference wherever the QP's active set stays the same, so each probe checks that it does at
# both ends of the difference and is skipped where it does not. The step is large enough that
# the cost's rounding noise (about 1e-12 here: QP solves, Cholesky factors) divided by the
# step stays far below the gradient (at 1e-6, probes of components 1e4x smaller than a
# sample's largest read errors of 1e-4 on some CPUs from noise alone), and small enough for
# the truncation error (measured: worst 5e-6 of 160 probes at 3e-5, against 2e-5 at 1e-6
# and 1.2e-5 at 1e-4). A component below 1e-3 of its sample's largest gradient is compared
# against that floor instead of itself, so rounding noise in a near-zero component is not
# read as a wrong gradient; a missing term or a wrong sign is still off by O(1).
FD_STEP = 3e-5


def _fd_errors(cost_fn, A, g, n, seed, h=FD_STEP, active_sets=None):
    """The worst relative error of ``g`` against central differences of ``cost_fn`` over
    ``n`` random coordinates of ``A``. ``active_sets``: the QP watcher's list (``_watch_qp``),
    to skip the probes whose active set changes within the difference; then at least 3 of 4
    probes must keep it, so that the check cannot quietly compare nothing."""
    rng = np.random.default_rng(seed)
    A0 = A.detach()
    if active_sets is not None:
        cost_fn(A0)
        base = active_sets[-1]["sol"].active.copy()
    errs, skipped = [], 0
    for _ in range(n):
        b, k, j = rng.integers(A.shape[0]), rng.integers(16), rng.integers(9)
        Ap, Am = A0.clone(), A0.clone()
        Ap[b, k, j] += h
        Am[b, k, j] -= h
        cp = cost_fn(Ap)[b].item()
        kept = active_sets is None or (active_sets[-1]["sol"].active[b] == base[b]).all()
        cm = cost_fn(Am)[b].item()
        kept = kept and (active_sets is None or (active_sets[-1]["sol"].active[b] == base[b]).all())
        if not kept:
            skipped += 1
            continue
        fd, gb = (cp - cm) / (2 * h), g[b, k, j].item()
        errs.append(abs(fd - gb) / max(abs(fd), abs(gb), 1e-3 * g[b].abs().max().item(), 1e-12))
    assert skipped <= n // 4, f"{skipped} of {n} probes changed the QP's active set within +-{h}"
    return max(errs)


@pytest.mark.parametrize("case", ["slow", "saturating"])
def test_exact_gradient_against_finite_differences(env, case, monkeypatch):
    u = env.unwrapped
    env.reset(seed=0)
    if case == "slow":
        A = line_actions(np.random.default_rng(1), 4, 0.1)
    else:
        A = _ramps(np.random.default_rng(20), 4, 3.0)
    seen = _watch_qp(monkeypatch)
    cost = u.tracking_cost(A)
    binding = _binding_wrench(seen[-1])
    # the slow references stay inside the wrench limits, the fast starts hit them
    assert (binding.sum() == 0) if case == "slow" else (binding.sum(axis=1) > 0).sum() >= 2, binding
    (g,) = torch.autograd.grad(cost.sum(), A)
    assert _fd_errors(lambda X: u.tracking_cost(X), A, g, 20, 0, active_sets=seen) < 1e-4


@pytest.mark.parametrize("wrong", ["frozen", "scaled"])
def test_the_finite_difference_check_fails_a_wrong_gradient(env, wrong, monkeypatch):
    """The check above is not vacuous: on the saturating references it rejects the frozen
    gradient (the release's approximation, which ignores how the QP's solution moves) and
    the exact gradient off by 0.1%."""
    u = env.unwrapped
    env.reset(seed=0)
    A = _ramps(np.random.default_rng(20), 4, 3.0)
    seen = _watch_qp(monkeypatch)
    if wrong == "frozen":
        (g,) = torch.autograd.grad(u.tracking_cost(A, gradient="frozen").sum(), A)
    else:
        (g,) = torch.autograd.grad(u.tracking_cost(A).sum(), A)
        g = g * 1.001
    assert _fd_errors(lambda X: u.tracking_cost(X), A, g, 20, 0, active_sets=seen) > 1e-4


def test_fast_starts_saturate_the_wrench_within_the_action_space(env, monkeypatch):
    """Climbing 0.9 m at 1.5 m/s or faster needs more thrust than the rotors give from the
    first input on; dropping it at 3 m/s or faster, to brake at the end of the drop."""
    u = env.unwrapped
    env.reset(seed=0)
    seen = _watch_qp(monkeypatch)
    u.tracking_cost(_vertical([1.5, 3.0, 4.5, -3.0, -4.5]))
    binding = _binding_wrench(seen[-1])
    assert (binding[:3, 0] > 0).all() and (binding[3:].sum(axis=1) > 0).all(), binding


def test_frozen_gradient_is_what_it_claims(env, monkeypatch):
    u = env.unwrapped
    env.reset(seed=0)
    A = line_actions(np.random.default_rng(7), 3, 0.6, rot=1.0)
    cost = u.tracking_cost(A, gradient="frozen")
    (g,) = torch.autograd.grad(cost.sum(), A)
    seen = _watch_qp(monkeypatch)
    u.tracking_cost(A.detach())
    du = seen[-1]["sol"].x.copy()  # the QP's solution at A, held fixed
    monkeypatch.setattr(uam_module, "solve_box_qp", lambda *args, **kw: SimpleNamespace(x=du))
    # with the solution held fixed nothing is solved within the difference: the cost is
    # smooth and far less noisy (measured 8e-10 at this step)
    assert _fd_errors(lambda X: u.tracking_cost(X, gradient="frozen"), A, g, 18, 1, h=1e-6) < 1e-6


def test_cost_rises_beyond_the_wrench_limits(env, monkeypatch):
    u = env.unwrapped
    env.reset(seed=0)
    seen = _watch_qp(monkeypatch)
    c = u.tracking_cost(_vertical([0.6, 1.5, 4.5]))
    binding = _binding_wrench(seen[-1]).sum(axis=1)
    assert binding[0] == 0 and binding[2] > 0, binding  # the fastest climb needs more thrust than there is
    assert c[0] < c[1] < c[2]
    # holding still costs what the estimated wrench (the carried peg's weight) will sag it
    # by; the plan alone holds it
    hold = torch.tensor(hold_action(0.0))[None]
    e = u.embodiment
    sag = e._cost_terms(u.data)["sag"]
    assert np.abs(sag).max() > 1e-3
    assert u.tracking_cost(hold)[0].item() == pytest.approx(float((e.knot_weights * sag * sag).sum()), abs=1e-3)
    e.observer.estimate[:] = 0.0
    assert u.tracking_cost(hold)[0] < 1e-3


@pytest.mark.parametrize("gradient", ["exact", "frozen"])
def test_the_adjoint_is_autograd_s_through_the_qp_layer(env, gradient):
    """``UAM.tracking_cost_grad`` (the residuals and their pull-back compiled, the QP's
    sensitivity written out) against its torch twin's autograd (``tests/oracles/uam_cost.py``,
    through ``box_qp.BoxQP``), with the active-set solver and with ProxSuite's guess polished:
    the same cost and gradient, on slow references and on ones past the wrench limits."""
    u = env.unwrapped
    env.reset(seed=0)
    for A in (line_actions(np.random.default_rng(9), 2, 0.3), _ramps(np.random.default_rng(20), 2, 3.0)):
        c, g = u.tracking_cost_grad(A.detach().numpy().copy(), gradient=gradient)
        for solver in ("active_set", "proxsuite"):
            X = A.detach().clone().requires_grad_(True)
            twin = uam_tracking_cost(u.embodiment, u.model, u.data, X, gradient, solver)
            (g_twin,) = torch.autograd.grad(twin.sum(), X)
            np.testing.assert_allclose(c, twin.detach().numpy(), rtol=1e-9, atol=1e-12)
            assert np.abs(g - g_twin.numpy()).max() <= 1e-7 * np.abs(g).max() + 1e-12, solver


def test_the_cost_s_problem_is_kept_per_state_and_equals_a_fresh_one(env):
    """A guided call costs many candidates from one state: the MPC problem is built once per
    state (``_cost_terms``); kept, it gives the fresh problem's cost and gradient bit for bit,
    and any change of the state (a step, a moved joint) builds it anew."""
    u = env.unwrapped
    emb = u.embodiment
    env.reset(seed=0)
    A = line_actions(np.random.default_rng(9), 2, 0.6)
    builds = []
    real = emb._problem
    emb._problem = lambda *a, **k: builds.append(1) or real(*a, **k)
    try:
        c1 = u.tracking_cost(A)
        (g1,) = torch.autograd.grad(c1.sum(), A)
        B = A.detach().clone().requires_grad_(True)
        c2 = u.tracking_cost(B * 1.0)
        (g2,) = torch.autograd.grad(c2.sum(), B)
        assert len(builds) == 1 and torch.equal(c1, c2) and torch.equal(g1, g2)
        emb._cost_cache = None  # a fresh build: the same bits
        c3 = u.tracking_cost(A.detach())
        assert len(builds) == 2 and torch.equal(c1.detach(), c3)
        u.data.qpos[emb.arm_qadr[0]] += 1e-3  # a moved joint is another state
        c4 = u.tracking_cost(A.detach())
        assert len(builds) == 3 and not torch.equal(c3, c4)
        u.data.qpos[emb.arm_qadr[0]] -= 1e-3
        env.step(hold_action(u.gripper.width(u.data)))  # (its control ticks build their own)
        n = len(builds)
        u.tracking_cost(A.detach())
        assert len(builds) == n + 1
    finally:
        del emb._problem
        env.reset(seed=0)


# ---------------------------------------------------------------- faults (the tick's: tests/test_uam_tick.py)
def test_leaving_the_arena_ends_the_episode_as_failure(env):
    u = env.unwrapped
    env.reset(seed=0)
    qa = u.embodiment.base_qadr
    u.data.qpos[qa:qa + 3] = [4.5, 0.0, 1.5]  # a stand-in for a controller that diverged
    mujoco.mj_forward(u.model, u.data)
    _, r, terminated, truncated, info = env.step(hold_action(0.0))
    assert terminated and r == pytest.approx(0.0) and not info["success"]
    assert "left the arena" in info["failure"]


def test_the_arena_and_floor_checks_at_their_edges(env):
    """UAM.failure's screen passes only states well inside; at the edges the checks decide."""
    from umiable_bench.embodiments.uam.robot import ARENA_LIMIT

    u = env.unwrapped
    env.reset(seed=0)
    e, qa = u.embodiment, u.embodiment.base_qadr
    r = ARENA_LIMIT / np.sqrt(3.0)
    for p, what in (([0.0, 0.0, 1.5], None), ([r, r, r * (1 - 1e-12)], None), ([r, r, r * (1 + 1e-9)], "left the arena"),
                    ([0.0, 3.999, 0.06], None), ([0.0, 0.0, 0.05], None), ([0.0, 0.0, 0.0499999], "hit the floor"),
                    ([-4.0000001, 0.0, 0.0], "left the arena")):
        u.data.qpos[qa:qa + 3] = p
        out = e.failure(u.model, u.data)
        assert (out is None) if what is None else (what in out), (p, out)


def test_nan_state_ends_the_episode_as_failure(env):
    u = env.unwrapped
    env.reset(seed=0)
    u.data.qvel[u.embodiment.base_dadr] = np.nan
    _, r, terminated, truncated, info = env.step(hold_action(0.0))
    assert terminated and "unstable" in info["failure"]


# ---------------------------------------------------------------- disturbance
@pytest.mark.parametrize("task", ["PegInHole", "RotateValve", "PickAndPlace", "OpenAndRetrieve"])
def test_disturbance_gives_about_three_centimetres_hover_error(task):
    """The calibration (benchmarks/calibrate_disturbance.py: 80 s per task) gives 2.7-3.2 cm;
    here two seeds of 20 s each, so the band has room for the estimate's spread."""
    env = gym.make(f"umiable/{task}-UAMDisturbed-v0")
    errs = []
    for seed in (0, 1):
        env.reset(seed=seed)
        errs.append(_hold_world_pose(env, 25))
    assert 0.02 <= np.concatenate(errs).mean() <= 0.04, np.concatenate(errs).mean()


def test_disturbance_is_deterministic_and_hidden_from_the_mpc():
    envs = [gym.make("umiable/PegInHole-UAMDisturbed-v0") for _ in range(2)]
    forces = []
    for e in envs:
        e.reset(seed=4)
        e.step(hold_action(0.0))
        forces.append(e.unwrapped.embodiment.disturbance)
    np.testing.assert_array_equal(*forces)
    assert np.linalg.norm(forces[0]) > 0
    # the MPC's model has no disturbance term: its state is the measured one only
    e = envs[0].unwrapped.embodiment
    assert not hasattr(e.dyn, "disturbance")


def test_disturbance_needs_a_force_for_the_task():
    with pytest.raises(ValueError, match="no disturbance force for task 'Elsewhere'"):
        UAMDisturbed().build(None, "Elsewhere")
    with pytest.raises(ValueError, match="'RotateValve'"):
        UAMDisturbed(force_range={"PegInHole": 10.0}).build(None, "RotateValve")


def test_the_compiled_screen_and_disturbance_are_numpys():
    """The UAM's one-call pieces against the numpy they replaced: the base's finite screen
    (``model_kernels.base_finite``) decides as the slices' checks, the disturbance's filter step
    (``model_kernels.disturb``) gives numpy's bits."""
    from umiable_bench.embodiments.uam import model_kernels as kern

    rng = np.random.default_rng(11)
    qa, da = 3, 2
    for trial in range(200):
        qpos, qvel = rng.normal(size=14) * 1e3, rng.normal(size=10) * 1e3
        if trial % 3:
            (qpos if trial % 2 else qvel)[rng.integers(0, 10)] = rng.choice([np.nan, np.inf, -np.inf, 1e308])
        want = bool(np.all(np.isfinite(qpos[qa:qa + 7])) and np.all(np.isfinite(qvel[da:da + 6])))
        assert kern.base_finite(qpos, qvel, qa, da) == want
        force, target = rng.normal(size=3), rng.normal(size=3) * 5
        xfrc = np.zeros((4, 6))
        expect = force.copy()
        expect += 0.02 * (target - expect)
        kern.disturb(force, target, 0.02, xfrc, 2)
        np.testing.assert_array_equal(force, expect)
        np.testing.assert_array_equal(xfrc[2, :3], expect)
        assert not xfrc[[0, 1, 3]].any() and not xfrc[2, 3:].any()
