"""The UAM's whole-body MPC (embodiments/uam/mpc.py and its 50 Hz tick): its configuration, the
condensing of the linearised horizon, what the QP predicts against the model it is built on,
its compiled construction against its numpy twin, the tick's solvers (the stage-wise Riccati
solve, the condensed exact solver, ProxSuite) on the tick's own QPs, and its fallbacks when a
solve fails."""
import gymnasium as gym
import numpy as np
import pytest

from umiable_bench import geometry as geo
from umiable_bench.embodiments import box_qp, proxsuite_qp
from umiable_bench.embodiments.uam import mpc_kernels, model_kernels
from umiable_bench.embodiments.uam.mpc import NR, MPCConfig, MPCProblem
from umiable_bench.embodiments.uam.model import NU, NX, State

from conftest import hold_action, line_actions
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
    mpc_kernels.condense(A, B, c, C, w, N, block, AB, s, G, M, H)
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
    """``MPCProblem``'s compiled construction (``mpc_kernels.problem``) against its numpy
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
    """``UAM.measured_state`` (one compiled read, ``model_kernels.measured_state``) against the
    numpy read of the same MuJoCo state, after a moving step: every field to 1e-12."""
    env = gym.make("umiable/PegInHole-UAMDisturbed-v0")
    env.reset(seed=1)
    a = np.zeros((16, 10))
    a[:, 3] = a[:, 7] = 1.0
    a[:, 0] = np.linspace(0.01, 0.1, 16)
    env.step(a)
    e, d = env.unwrapped.embodiment, env.unwrapped.data
    assert np.abs(d.qvel).max() > 0.01
    assert np.abs(d.qvel[e.arm_dadr]).max() > 0.01  # the arm's rates enter the locked velocity
    got, want = e.measured_state(d), measured_state(e, d)
    for f in ("p", "R", "v", "w", "th", "f"):
        np.testing.assert_allclose(getattr(got, f), getattr(want, f), rtol=0, atol=1e-12, err_msg=f)


# ---------------------------------------------------------------- the 50 Hz tick
@pytest.fixture(scope="module")
def env():
    e = gym.make("umiable/PegInHole-UAM-v0")
    e.reset(seed=0)
    return e


def test_the_tick_s_problem_is_its_numpy_twin_along_an_episode(env):
    """The 50 Hz tick's condensed problem (``mpc_kernels``: the state read, the problem and
    the linear term) against its numpy twin (``tests/oracles/mpc_problem.py``) on states
    recorded along a moving episode: the same QP within rounding (the drift terms, a
    difference of two nearly equal states, carry the most: 2e-7 relative measured). Measured:
    H 3e-9 relative (the linearisation's forward differences, step 1e-7, turn rounding of the
    hover input into 1e-9), g 9e-8; bounds 30-50x that. (The solvers on these QPs:
    the next test.)"""
    from umiable_bench.reference import Reference

    u = env.unwrapped
    e = u.embodiment
    env.reset(seed=3)
    actions = line_actions(np.random.default_rng(4), 3, 0.3).detach().numpy().astype(np.float32)
    worst = {"H": 0.0, "g": 0.0}
    try:
        for a in actions:
            a[:, 9] = u.gripper.width(u.data)
            ref = Reference.from_action(e.ee_pose(u.data), a, u.gripper.width(u.data))
            prob, x = e._problem(u.data, e.control_config, rows=False)
            twin = mpc_problem(e.dyn, e.arm, x, e.control_config, e.theta_ref, e.u_lb, e.u_ub)
            p_ref, R_ref, _ = ref.sample(0.04 * np.arange(1, 17))
            g_twin = twin.linear_term(twin.reference_residuals(p_ref[None], R_ref[None]))[0]
            worst["H"] = max(worst["H"], np.abs(prob.H - twin.H).max() / np.abs(twin.H).max())
            worst["g"] = max(worst["g"], np.abs(prob.linear_term_at(p_ref, R_ref) - g_twin).max() / np.abs(g_twin).max())
            env.step(a)
    finally:
        env.reset(seed=0)
    assert worst["H"] < 1e-7 and worst["g"] < 5e-6, worst


def test_the_exact_ticks_solve_the_qp_proxsuite_solves_to_its_tolerance(env):
    """The tick's solvers on the tick's own QPs along a moving episode: the stage-wise
    Riccati solve (``tick_qp="riccati"``, the default) and the condensed exact solver
    (``box_qp.ExactBoxQP``) find the same minimiser to rounding (measured 1e-13 relative;
    bound 1e-9) with the same active set, and after the command's rounding to 1e-6 the same
    command within one rounding step (identical in 1015 of 1015 ticks of a 20 s disturbed
    episode, 642 of them with a bound active); the exact solution meets the KKT conditions
    and never has a higher objective than ProxSuite's (warm-started to 1e-6, the tick before
    issue 18), whose command is within its tolerance (measured 2.2e-4 N apart at most from a
    cold start; bound 10x that). The same state gives the same command bits twice."""
    import copy

    from umiable_bench.reference import Reference

    u = env.unwrapped
    e = u.embodiment
    assert e.tick_qp == "riccati"
    env.reset(seed=3)
    actions = line_actions(np.random.default_rng(4), 3, 0.4).detach().numpy().astype(np.float32)
    jump = hold_action()[None].astype(np.float32).repeat(2, axis=0)  # 0.9 m up and 0.5 m over at once:
    jump[:, :, :3] = [0.5, 0.0, 0.9]  # the wrench saturates
    actions = np.concatenate([actions, jump])
    worst = {"proxsuite": 0.0, "riccati": 0.0, "riccati_x": 0.0}
    n_active = 0
    try:
        for a in actions:
            a[:, 9] = u.gripper.width(u.data)
            ref = Reference.from_action(e.ee_pose(u.data), a, u.gripper.width(u.data))
            prob, _ = e._problem(u.data, e.control_config, rows=False)
            p_ref, R_ref, _ = ref.sample(0.04 * np.arange(1, 17))
            H, g = prob.H[None], prob.linear_term_at(p_ref, R_ref)[None]
            lb, ub = prob.lb[None], prob.ub[None]
            x, ok = box_qp.ExactBoxQP(prob.n).solve_raw(H, g, lb, ub)
            raw, ok_p = proxsuite_qp.ProxsuiteBoxQP(prob.n, eps_abs=1e-6).solve_raw(H, g, lb, ub)
            assert ok.all() and ok_p.all()
            active = np.where(x <= lb, box_qp.LOWER, np.where(x >= ub, box_qp.UPPER, box_qp.FREE))
            n_active += int(active.any())
            sol = box_qp.BoxQPSolution(x, active, H, ok)
            _assert_kkt_box(H, g, lb, ub, sol)
            obj = lambda v: 0.5 * v @ H[0] @ v + g[0] @ v  # noqa: E731
            assert obj(x[0]) <= obj(np.clip(raw[0], lb[0], ub[0])) + 1e-12 * abs(obj(x[0]))
            e._qp, e._prev = e._control_qp(), None
            du, u_bar, _, _, solved = e._solve_stages(copy.deepcopy(u.data), p_ref, R_ref)
            assert solved
            np.testing.assert_array_equal(u_bar, prob.u_bar)
            np.testing.assert_array_equal(e._active.reshape(-1), active[0])
            worst["riccati_x"] = max(worst["riccati_x"], np.abs(du - x[0]).max() / max(np.abs(x).max(), 1.0))
            cmd = {}
            for q in ("riccati", "exact", "proxsuite", "riccati"):
                e.tick_qp = q
                d = copy.deepcopy(u.data)
                e._qp, e._prev = e._control_qp(), None
                assert e.control(u.model, d, ref, 0.0) == {"status": "ok"}
                if q in cmd:
                    np.testing.assert_array_equal(d.ctrl, cmd[q])
                cmd[q] = d.ctrl.copy()
            for q in ("proxsuite", "riccati"):
                worst[q] = max(worst[q], np.abs(cmd["exact"] - cmd[q]).max())
            e.tick_qp = "riccati"
            env.step(a)
    finally:
        e.tick_qp = "riccati"
        e._qp, e._prev = e._control_qp(), None
        env.reset(seed=0)
    assert n_active >= 1  # the test reaches a bound
    assert worst["riccati_x"] < 1e-9, worst
    assert worst["riccati"] <= 1.5e-6, worst  # one step of the command's rounding
    assert worst["proxsuite"] < 2e-3, worst  # N, N m, rad


def test_the_tick_with_its_command_in_one_call_is_the_tick_then_the_command(monkeypatch):
    """``mpc_kernels.tick_command`` (the knots read off the reference's grid, the stage-wise
    tick and the command: rounded, clipped and written to ``ctrl`` in one call, what
    ``UAM.control`` runs on the grid) against the same tick through ``_solve_stages`` and the
    numpy command it replaced (``Reference.grid_knots`` patched to say "off the grid"): the
    same episode bit for bit, the controller's statuses, its last solution and the active
    set included, along moving references and two that saturate the wrench."""
    from umiable_bench.embodiments.uam import mpc_kernels
    from umiable_bench.reference import Reference

    calls = {"n": 0}
    real = mpc_kernels.tick_command

    def counted(*args):
        calls["n"] += 1
        return real(*args)

    monkeypatch.setattr(mpc_kernels, "tick_command", counted)
    actions = line_actions(np.random.default_rng(5), 3, 0.4).detach().numpy()
    jump = hold_action()[None].repeat(2, axis=0)
    jump[:, :, :3] = [0.5, 0.0, 0.9]  # the wrench saturates
    actions = np.concatenate([actions, jump])
    runs = {}
    for fused in (True, False):
        if not fused:
            monkeypatch.setattr(Reference, "grid_knots", lambda self, t, spacing: None)
        env = gym.make("umiable/PegInHole-UAMDisturbed-v0")
        env.reset(seed=2)
        u = env.unwrapped
        rows, infos = [], []
        for a in actions:
            a = a.copy()
            a[:, 9] = u.gripper.width(u.data)
            *_, info = env.step(a)
            infos.append(info["controller"])
            rows.append(np.concatenate([u.data.qpos, u.data.qvel, u.data.ctrl, u.embodiment._prev.ravel(),
                                        u.embodiment._active.ravel()]))
        runs[fused] = np.array(rows), infos, calls["n"]
        calls["n"] = 0
    assert runs[True][2] >= 40 * len(actions) and runs[False][2] == 0  # each path ran as meant
    assert runs[True][1] == runs[False][1]
    np.testing.assert_array_equal(runs[True][0], runs[False][0])
    n_active = env.unwrapped.embodiment._active.size
    assert (runs[True][0][:, -n_active:] != box_qp.FREE).any()  # a bound was active at some step's end


def test_a_riccati_solve_that_does_not_finish_falls_back_to_the_condensed_qp(monkeypatch):
    """Where the stage-wise solve reports a stage not positive definite or an active set that
    did not settle, the tick solves the condensed QP with the dense exact solver (the command
    ``tick_qp="exact"`` gives, bit for bit), says so in the step's controller info
    (``lqr_fallbacks``) and starts the next tick from no active bound."""
    from umiable_bench.embodiments.uam import lqr_kernels, mpc_kernels

    env = gym.make("umiable/PegInHole-UAM-v0")
    u = env.unwrapped
    ctrl = {}
    for q in ("exact", "riccati"):
        u.embodiment.tick_qp = q
        env.reset(seed=0)
        if q == "riccati":  # both entries: the tick alone and the tick with its command
            monkeypatch.setattr(mpc_kernels, "tick", lambda *args: lqr_kernels.NOT_SETTLED)
            monkeypatch.setattr(mpc_kernels, "tick_command", lambda *args: lqr_kernels.NOT_SETTLED)
        _, _, term, trunc, info = env.step(hold_action(0.0))
        assert info["controller"]["status"] == "ok" and not term
        ctrl[q] = u.data.ctrl.copy()
    assert info["controller"]["lqr_fallbacks"] == 1 and info["controller"]["ticks"] == 40  # (a step's maximum)
    assert not u.embodiment._active.any()
    np.testing.assert_array_equal(ctrl["riccati"], ctrl["exact"])


def _assert_kkt_box(H, g, lo, hi, sol, tol=1e-9):
    r = np.einsum("bij,bj->bi", H, sol.x) + g
    free = sol.active == box_qp.FREE
    scale = np.abs(g).max()
    assert np.all(sol.x >= lo) and np.all(sol.x <= hi)
    assert np.all(np.abs(r[free]) < tol * scale)
    assert np.all(r[sol.active == box_qp.LOWER] > -tol * scale)
    assert np.all(r[sol.active == box_qp.UPPER] < tol * scale)


@pytest.mark.parametrize("tick_qp", ["riccati", "exact", "proxsuite"])
def test_qp_failure_falls_back_to_shifted_solution_then_hover(monkeypatch, tick_qp):
    """(riccati: its stage-wise solve and then the condensed QP's both fail.)"""
    from umiable_bench.embodiments.uam import lqr_kernels, mpc_kernels

    env = gym.make("umiable/PegInHole-UAM-v0")
    u = env.unwrapped
    u.embodiment.tick_qp = tick_qp
    env.reset(seed=0)
    if tick_qp == "riccati":  # both entries: the tick alone and the tick with its command
        monkeypatch.setattr(mpc_kernels, "tick", lambda *args: lqr_kernels.NOT_POSITIVE)
        monkeypatch.setattr(mpc_kernels, "tick_command", lambda *args: lqr_kernels.NOT_POSITIVE)
    solver = {"exact": box_qp.ExactBoxQP, "riccati": box_qp.ExactBoxQP, "proxsuite": proxsuite_qp.ProxsuiteBoxQP}[tick_qp]
    assert type(u.embodiment._qp) is solver
    calls = {"n": 0}
    real = solver.solve_raw

    def flaky(self, H, g, lo, hi, slots=None):
        calls["n"] += 1
        if calls["n"] > 3:
            return np.full(g.shape, np.nan), np.zeros(g.shape[0], dtype=bool)
        return real(self, H, g, lo, hi, slots)

    monkeypatch.setattr(solver, "solve_raw", flaky)
    _, _, term, trunc, info = env.step(hold_action(0.0))
    assert info["controller"]["status"] == "qp_failed_shifted_previous"
    assert not term
    env.reset(seed=0)  # a fresh episode has no previous solution: hover
    calls["n"] = 100
    _, _, term, trunc, info = env.step(hold_action(0.0))
    assert info["controller"]["status"] == "qp_failed_hover"
