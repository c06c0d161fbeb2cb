"""The UAM's condensed MPC QP (embodiments/mpc.py): its configuration, the condensing of the
linearised horizon, and what the QP predicts against the model it is built on."""
import gymnasium as gym
import numpy as np
import pytest

from umiable_bench import geometry as geo
from umiable_bench.embodiments import uam_kernels
from umiable_bench.embodiments.mpc import NR, MPCConfig, MPCProblem
from umiable_bench.embodiments.uam_model import NU, NX, State

from oracles.mpc_problem import measured_state, mpc_problem


@pytest.fixture(scope="module")
def uam():
    env = gym.make("umiable/PegInHole-UAM-v0")
    env.reset(seed=0)
    return env.unwrapped


def test_config_validation():
    assert MPCConfig(horizon=16, input_block=2).n_inputs == 8
    for kw, match in [(dict(horizon=16.0), "integer"), (dict(input_block=1.5), "integer"),
                      (dict(horizon=10, input_block=3), "multiple"), (dict(horizon=0), "multiple"),
                      (dict(dt=0.0), "dt must be positive"), (dict(dt=float("nan")), "dt must be positive")]:
        with pytest.raises(ValueError, match=match):
            MPCConfig(**kw)


@pytest.mark.parametrize("block", [1, 2])
def test_condensed_prediction_equals_the_recursion(uam, block):
    """M du + drift equals the residuals of the linear recursion dx+ = A dx + B du + c with
    each input held for ``block`` knots, and H is the Gauss-Newton Hessian of those rows."""
    e = uam.embodiment
    cfg = MPCConfig(horizon=8, dt=0.1, input_block=block)
    prob, x = e._problem(uam.data, cfg)
    A, B, c, _ = e.dyn.linearize(x, prob.u_bar[None], cfg.dt)
    rng = np.random.default_rng(block)
    C, w = rng.normal(size=(NR, NX)), rng.uniform(0.5, 2.0, NR)
    N, nb = cfg.horizon, cfg.n_inputs
    AB, s, G = np.empty((N, NX, NU)), np.empty((N, NX)), np.empty((N, NR, NU))
    M, H = np.empty((N, NR, nb * NU)), np.empty((nb * NU, nb * NU))
    uam_kernels.condense(A, B, c, C, w, N, block, AB, s, G, M, H)
    du = rng.normal(size=(nb, NU))
    dx = np.zeros(NX)
    for k in range(N):
        dx = A @ dx + B @ du[k // block] + c
        np.testing.assert_allclose(M[k] @ du.reshape(-1) + C @ s[k], C @ dx, rtol=1e-9, atol=1e-9)
    Mf = M.reshape(N * NR, -1)
    np.testing.assert_allclose(H, Mf.T @ (np.tile(w, N)[:, None] * Mf), rtol=1e-9, atol=1e-9)
    assert prob.n == nb * NU


def _hover_state(e, data, v=(0.0, 0.0, 0.0)):
    """The measured pose and arm angles, at rest (or moving at ``v``, body frame) with the
    rotors giving the hover wrench."""
    x = e.measured_state(data)
    e.dyn.set_configuration(x.th[0])
    return State(x.p, x.R, np.array([v], dtype=float), np.zeros((1, 3)), x.th, e.dyn.hover_wrench(x.R))


def _ee_rollout(e, x, prob, du, cfg):
    """The model's tcp (world position, rotation) at knots 1..N under ``u_bar + du``."""
    ps, Rs = [], []
    for k in range(cfg.horizon):
        x = e.dyn.step(x, (prob.u_bar + du[k // cfg.input_block])[None], cfg.dt)
        a, R_a = e.arm.fk(x.th[0])
        ps.append(x.p[0] + x.R[0] @ a)
        Rs.append(x.R[0] @ R_a)
    return np.array(ps), np.array(Rs)


@pytest.mark.parametrize("block", [1, 2])
def test_ee_rows_are_the_models_first_order_response(uam, block):
    """From hover, ``M_ee du`` is the derivative of the model's tcp trajectory (RK4 rollout,
    Pinocchio's kinematics) in the inputs: world position and body-frame rotation vector."""
    e = uam.embodiment
    cfg = MPCConfig(horizon=6, dt=0.04, input_block=block)
    x = _hover_state(e, uam.data)
    prob = MPCProblem(e.dyn, e.arm, x, cfg, x.th[0], e.u_lb, e.u_ub)
    np.testing.assert_allclose(prob.r_ee_drift, 0.0, atol=1e-9)  # hover: nothing drifts
    rng = np.random.default_rng(block)
    d = rng.normal(size=(cfg.n_inputs, NU)) * np.r_[[2.0] * 3, [0.2] * 3, [0.05] * 4]
    lin = (prob.M_ee @ d.reshape(-1)).reshape(cfg.horizon, 6)
    h = 1e-4
    (pp, Rp), (pm, Rm) = _ee_rollout(e, x, prob, h * d, cfg), _ee_rollout(e, x, prob, -h * d, cfg)
    fd_p = (pp - pm) / (2 * h)
    fd_R = geo.so3_log(np.swapaxes(Rm, -1, -2) @ Rp) / (2 * h)
    assert np.abs(lin[:, :3]).max() > 1e-3 and np.abs(lin[:, 3:]).max() > 1e-3  # it moves
    np.testing.assert_allclose(lin[:, :3], fd_p, atol=1e-5 * np.abs(fd_p).max())
    np.testing.assert_allclose(lin[:, 3:], fd_R, atol=1e-5 * np.abs(fd_R).max())


def test_drift_is_the_models_free_motion(uam):
    """Moving at 5 cm/s with the hover wrench, the residuals' drift is where the model's tcp
    goes with no input change (to first order in the motion)."""
    e = uam.embodiment
    cfg = MPCConfig(horizon=8, dt=0.04)
    x = _hover_state(e, uam.data, v=(0.05, -0.03, 0.02))
    prob = MPCProblem(e.dyn, e.arm, x, cfg, x.th[0], e.u_lb, e.u_ub)
    p, _ = _ee_rollout(e, x, prob, np.zeros((cfg.n_inputs, NU)), cfg)
    moved = p - prob.p_ee
    assert np.linalg.norm(moved[-1]) > 0.01
    np.testing.assert_allclose(prob.r_ee_drift[:, :3], moved, atol=1e-6 * np.linalg.norm(moved[-1]))


def test_bounds_hessian_and_linear_term(uam):
    e = uam.embodiment
    cfg = MPCConfig(horizon=8, dt=0.1, input_block=2)
    prob, x = e._problem(uam.data, cfg)
    # the inputs are deviations from the hover wrench and the current angles
    np.testing.assert_allclose(prob.u_bar[:6], e.dyn.hover_wrench(x.R)[0])
    np.testing.assert_array_equal(prob.lb, np.tile(e.u_lb - prob.u_bar, 4))
    np.testing.assert_array_equal(prob.ub, np.tile(e.u_ub - prob.u_bar, 4))
    np.testing.assert_array_equal(prob.H, prob.H.T)
    assert np.linalg.eigvalsh(prob.H).min() > 0
    # g is linear in the EE residuals: g(r) = g_fixed + G_ee r, and G_ee = M_ee^T diag(w_ee)
    rng = np.random.default_rng(0)
    r1, r2 = rng.normal(size=(2, 1, cfg.horizon, 6))
    g1, g2, g0 = prob.linear_term(r1), prob.linear_term(r2), prob.linear_term(np.zeros((1, cfg.horizon, 6)))
    np.testing.assert_allclose(g0[0], prob.g_fixed)
    np.testing.assert_allclose(g1 + g2 - g0, prob.linear_term(r1 + r2), atol=1e-9)
    np.testing.assert_allclose(g1[0] - g0[0], prob.M_ee.T @ (prob.w_ee * r1.reshape(-1)), atol=1e-9)
    # at the tcp's own pose the reference residuals are the drift alone
    np.testing.assert_allclose(prob.reference_residuals(prob.p_ee[None, None], prob.R_ee[None, None]),
                               prob.r_ee_drift[None], atol=1e-12)


@pytest.mark.parametrize("config", [MPCConfig(horizon=16, dt=0.04), MPCConfig(horizon=16, dt=0.1, input_block=2)])
def test_compiled_problem_equals_the_numpy_construction(uam, config):
    """``MPCProblem``'s compiled construction (``uam_kernels.problem``) against its numpy
    twin (``tests/oracles/mpc_problem.py``), the controller's and the tracking cost's configuration, with the stacked rows
    and (one knot per input) without them. Rounding only: the forward-difference
    linearisation turns 1e-16 into about 1e-9 (measured 3e-9), the drift, a difference of
    nearly equal states, carries 2e-7 relative."""
    e = uam.embodiment
    x = e.measured_state(uam.data)
    e.dyn.set_configuration(x.th[0])
    ref = mpc_problem(e.dyn, e.arm, x, config, e.theta_ref, e.u_lb, e.u_ub)
    for rows in (True, False):
        got = MPCProblem(e.dyn, e.arm, x, config, e.theta_ref, e.u_lb, e.u_ub, rows=rows)
        names = ["u_bar", "H", "lb", "ub", "p_ee", "R_ee"] + (["M_ee", "G_ee"] if rows or config.input_block > 1 else [])
        for name in names:
            a, b = getattr(got, name), getattr(ref, name)
            assert a.shape == b.shape and np.abs(a - b).max() <= 1e-7 * np.abs(b).max(), name
        for name in ("g_fixed", "r_ee_drift"):
            a, b = getattr(got, name), getattr(ref, name)
            assert np.abs(a - b).max() <= 1e-5 * np.abs(b).max() + 1e-12, name
        p_ref = ref.p_ee + np.random.default_rng(1).normal(0, 0.02, (config.horizon, 3))
        R_ref = np.broadcast_to(geo.so3_exp(np.array([0.05, -0.02, 0.1])) @ ref.R_ee, (config.horizon, 3, 3))
        g_ref = ref.linear_term(ref.reference_residuals(p_ref[None], R_ref[None]))[0]
        assert np.abs(got.linear_term_at(p_ref, R_ref) - g_ref).max() <= 1e-6 * np.abs(g_ref).max()
        if not rows and config.input_block == 1:
            with pytest.raises(ValueError, match="without its residual rows"):
                got.M_ee


def test_the_measured_state_is_its_numpy_twin():
    """``UAM.measured_state`` (one compiled read, ``uam_kernels.measured_state``) against the
    numpy read of the same MuJoCo state, after a moving step: every field to 1e-12."""
    env = gym.make("umiable/PegInHole-UAMDisturbed-v0")
    env.reset(seed=1)
    a = np.zeros((16, 10))
    a[:, 3] = a[:, 7] = 1.0
    a[:, 0] = np.linspace(0.01, 0.1, 16)
    env.step(a)
    e, d = env.unwrapped.embodiment, env.unwrapped.data
    assert np.abs(d.qvel).max() > 0.01
    got, want = e.measured_state(d), measured_state(e, d)
    for f in ("p", "R", "v", "w", "th", "f"):
        np.testing.assert_allclose(getattr(got, f), getattr(want, f), rtol=0, atol=1e-12, err_msg=f)
