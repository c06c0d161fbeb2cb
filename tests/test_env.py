"""The Gymnasium API of every registered id, determinism, bad input and faults."""
import math
import gymnasium as gym
import mujoco
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from umiable_bench import registry
from umiable_bench.embodiments.oracle import Oracle
from umiable_bench.env import UmiEnv
from conftest import hold_action


@pytest.mark.parametrize("env_id", registry.env_ids())
def test_check_env(env_id):
    env = gym.make(env_id)
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


def test_every_task_and_embodiment_is_registered():
    ids = set(registry.env_ids())
    for t in ("OpenAndRetrieve", "PegInHole", "RotateValve", "PickAndPlace"):
        assert f"umiable/{t}-Oracle-v0" in ids
        assert f"umiable/{t}-Oracle-v0" in gym.registry


def test_determinism():
    rng = np.random.default_rng(3)
    actions = []
    for _ in range(4):
        a = hold_action(rng.uniform(0, 0.08))
        a[:, :3] = np.cumsum(rng.normal(0, 0.01, (16, 3)), axis=0)
        actions.append(a)
    runs = []
    for _ in range(2):
        env = gym.make("umiable/PickAndPlace-Oracle-v0")
        obs, _ = env.reset(seed=11)
        trace = [obs]
        for a in actions:
            obs, r, te, tr, info = env.step(a)
            trace.append((obs, r, te, tr, info["tracking_error"]))
        runs.append(trace)
    a, b = runs
    for k in a[0]:
        np.testing.assert_array_equal(a[0][k], b[0][k])
    for x, y in zip(a[1:], b[1:]):
        for k in x[0]:
            np.testing.assert_array_equal(x[0][k], y[0][k])
        assert x[1:] == y[1:]


def test_different_seeds_randomise_the_scene():
    env = gym.make("umiable/PickAndPlace-Oracle-v0")
    o1, _ = env.reset(seed=0)
    o2, _ = env.reset(seed=1)
    assert not np.allclose(o1["keypoints"], o2["keypoints"])


def test_observation_layout_and_start_pose():
    env = gym.make("umiable/PegInHole-Oracle-v0")
    obs, info = env.reset(seed=0)
    assert obs["ee_pos"].shape == (2, 3) and obs["keypoints"].shape == (2, 4, 3)
    # at the start the pose relative to the start is the identity
    np.testing.assert_allclose(obs["ee_pos"][-1], 0, atol=1e-6)
    np.testing.assert_allclose(obs["ee_rot6d"][-1], [1, 0, 0, 0, 1, 0], atol=1e-6)
    a = hold_action(0.0)
    a[:, 2] = -0.05  # 5 cm back along the tcp z axis (up, as the tcp points down)
    obs, *_ = env.step(a)
    np.testing.assert_allclose(obs["ee_pos"][-1], [0, 0, -0.05], atol=2e-3)


def test_rgb_observation():
    env = gym.make("umiable/PickAndPlace-Oracle-v0", obs_mode="rgb", image_size=64)
    obs, _ = env.reset(seed=0)
    assert obs["wrist_rgb"].shape == (2, 64, 64, 3) and obs["wrist_rgb"].dtype == np.uint8
    assert obs["wrist_rgb"].std() > 5  # an actual picture, not a blank
    obs, *_ = env.step(hold_action())
    assert obs["wrist_rgb"].shape == (2, 64, 64, 3)


def test_oracle_tracks_a_moving_reference():
    env = gym.make("umiable/PickAndPlace-Oracle-v0")
    env.reset(seed=0)
    a = hold_action()
    a[:, 0] = np.linspace(0.03, 0.48, 16)  # 0.3 m/s
    _, _, _, _, info = env.step(a)
    assert info["tracking_error"] < 2e-3
    assert info["controller"]["status"] == "ok"


def test_truncated_at_time_limit():
    env = gym.make("umiable/PegInHole-Oracle-v0")
    env.reset(seed=0)
    steps, truncated = 0, False
    while not truncated:
        _, r, terminated, truncated, info = env.step(hold_action(0.0))
        assert not terminated
        steps += 1
    assert info["time"] == pytest.approx(50.0, abs=0.81)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(hold_action())


# ---------------------------------------------------------------- bad input
@pytest.fixture(scope="module")
def env():
    e = gym.make("umiable/PickAndPlace-Oracle-v0")
    e.reset(seed=0)
    return e


@pytest.mark.parametrize("shape", [(16, 9), (8, 10), (10,), (1, 16, 10)])
def test_wrong_action_shape(env, shape):
    with pytest.raises(ValueError, match=r"shape \(16, 10\)"):
        env.step(np.zeros(shape))


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_action(env, value):
    a = hold_action()
    a[5, 1] = value
    with pytest.raises(ValueError, match="non-finite.*waypoint 5, column 1"):
        env.step(a)


def test_rotation_that_is_not_a_rotation(env):
    a = hold_action()
    a[3, 3:9] = [1, 0, 0, 2, 0, 0]  # parallel columns
    with pytest.raises(ValueError, match="rot6d"):
        env.step(a)
    a = hold_action()
    a[0, 3:9] = 0.0
    with pytest.raises(ValueError, match="rot6d"):
        env.step(a)


def test_gripper_width_out_of_range(env):
    a = hold_action()
    a[2, 9] = 0.5  # half a metre: wrong units
    with pytest.raises(ValueError, match=r"gripper width 0.5000 m at waypoint 2.*\[0, 0.08\]"):
        env.step(a)


def test_gripper_width_slightly_out_is_clipped():
    env = gym.make("umiable/PickAndPlace-Oracle-v0")
    env.reset(seed=0)
    a = hold_action(0.085)
    a[:, 9] = [0.085] * 8 + [-0.004] * 8
    clipped = env.unwrapped.validate_action(a)
    assert clipped[:, 9].max() == pytest.approx(0.08, abs=1e-12) and clipped[:, 9].min() == pytest.approx(0.0, abs=1e-12)
    env.step(a)


def test_unknown_names_and_keywords():
    with pytest.raises(gym.error.Error):
        gym.make("umiable/PickAndPlace-Nonexistent-v0")
    with pytest.raises(ValueError, match="unknown task 'Juggle'.*PegInHole"):
        registry.make("Juggle", "Oracle")
    with pytest.raises(ValueError, match="unknown embodiment 'Spot'.*Oracle"):
        registry.make("PegInHole", "Spot")
    with pytest.raises(TypeError, match="unknown keyword.*'colour'"):
        gym.make("umiable/PegInHole-Oracle-v0", colour="red")
    with pytest.raises(ValueError, match="obs_mode 'depth'"):
        gym.make("umiable/PegInHole-Oracle-v0", obs_mode="depth")
    with pytest.raises(ValueError, match="n_obs_steps"):
        gym.make("umiable/PegInHole-Oracle-v0", n_obs_steps=0)


def test_tracking_cost_oracle_is_zero_with_zero_gradient(env):
    acts = torch.randn(4, 16, 10, dtype=torch.float64)
    acts[..., :3] = acts[..., :3].clamp(-1.0, 1.0)  # within the action space
    acts[..., 9] = 0.04
    acts.requires_grad_(True)
    cost = env.unwrapped.tracking_cost(acts)
    assert cost.shape == (4,) and torch.all(cost == 0)
    (g,) = torch.autograd.grad(cost.sum(), acts)
    assert torch.all(g == 0)
    with pytest.raises(ValueError, match=r"shape \[B, 16, 10\], got \[16, 10\]"):
        env.unwrapped.tracking_cost(torch.zeros(16, 10))
    with pytest.raises(ValueError, match="NaN"):
        env.unwrapped.tracking_cost(torch.full((1, 16, 10), float("nan")))
    with pytest.raises(ValueError, match="gradient mode 'fd'"):
        env.unwrapped.tracking_cost(torch.zeros(1, 16, 10), gradient="fd")


# ---------------------------------------------------------------- faults
class _ExplodingOracle(Oracle):
    """An Oracle whose physics blows up after a while (a stand-in for an unstable sim)."""

    name = "ExplodingOracle"

    def physics_step(self, model, data, nstep):
        mujoco.mj_step(model, data, nstep)
        if data.time > 0.5:
            data.qvel[:] = np.nan


def test_unstable_simulation_ends_episode_as_failure():
    env = UmiEnv("PickAndPlace", _ExplodingOracle())
    env.reset(seed=0)
    terminated = False
    for _ in range(3):
        _, r, terminated, truncated, info = env.step(hold_action())
        if terminated:
            break
    assert terminated and r == pytest.approx(0.0) and not info["success"]
    assert "unstable" in info["failure"]


def _moving_actions(n: int, seed: int) -> list[np.ndarray]:
    """Actions that move and turn the tcp and open and close the gripper."""
    from umiable_bench import geometry as geo

    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        a = hold_action(rng.uniform(0.0, 0.08))
        s = np.arange(1, 17)[:, None] / 16
        a[:, :3] = s * rng.uniform(-0.05, 0.05, 3)
        R = np.stack([geo.rot_z(x) for x in s[:, 0] * rng.uniform(-0.3, 0.3)])
        a[:, 3:6], a[:, 6:9] = R[:, :, 0], R[:, :, 1]
        out.append(a)
    return out


@pytest.mark.parametrize("env_id", ["umiable/PegInHole-Oracle-v0", "umiable/RotateValve-UR10e-v0",
                                    "umiable/PickAndPlace-UAMDisturbed-v0"])
def test_a_step_s_tracking_errors_are_its_ticks_against_the_reference(env_id):
    """A step's tracking errors (the tcp's pose kept by the compiled tick end, the errors of
    all ticks at once) against the plain per-tick computation: the tcp pose read after each
    tick's physics, against the reference at the tick's end (``math.dist`` and
    ``|vee(R_ref^T R - R^T R_ref)| / 2``), their mean and maximum; and every waypoint's frame
    made from the state it ends in (the observation's last frame, and the recorded ones)."""
    env = gym.make(env_id, record_frames=True)
    u = env.unwrapped
    env.reset(seed=2001)
    poses: list[np.ndarray] = []
    physics = u.embodiment.physics_step

    def recording(m, d, n):
        physics(m, d, n)
        poses.append(u.embodiment.ee_pose(d))

    u.embodiment.physics_step = recording
    for a in _moving_actions(3, seed=4):
        poses.clear()
        obs, _, term, trunc, info = env.step(a)
        ref = u._last_ref
        errs_p, errs_r = [], []
        for i, T in enumerate(poses):
            p_ref, R_ref = ref.pose_at((i + 1) * 0.02)
            errs_p.append(math.dist(T[:3, 3], p_ref))
            M = R_ref.T @ T[:3, :3]
            errs_r.append(0.5 * math.hypot(M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]))
        assert len(poses) == 40 and info["controller"]["ticks"] == 40
        assert info["tracking_error"] == pytest.approx(np.mean(errs_p), rel=1e-12, abs=1e-15)
        assert info["tracking_error_max"] == pytest.approx(np.max(errs_p), rel=1e-12, abs=1e-15)
        assert info["rotation_error"] == pytest.approx(np.mean(errs_r), rel=1e-12, abs=1e-15)
        now = u._frame(render=False)
        for key in ("ee_pos", "ee_rot6d", "gripper_width", "keypoints"):
            np.testing.assert_array_equal(obs[key][-1], np.clip(now[key], -10.0, 10.0))
        assert len(info["frames"]) == 8
        np.testing.assert_array_equal(info["frames"][-1]["ee_pose_world"], u.embodiment.ee_pose(u.data))
    env.close()


@pytest.mark.parametrize("task", ["PegInHole", "OpenAndRetrieve"])
def test_a_step_ends_at_the_waypoint_that_succeeds_and_the_tick_that_fails(task):
    """A step stops at the waypoint whose success check passes (its time on the 0.1 s grid)
    and at the tick whose embodiment failure fires (its time on the 50 Hz grid), its
    observation the frames of the waypoints it finished."""
    env = gym.make(f"umiable/{task}-Oracle-v0")
    u = env.unwrapped
    acts = _moving_actions(3, seed=7)
    env.reset(seed=2003)
    for a in acts:
        env.step(a)
    checks, real = iter(range(100)), u.task.success
    u.task.success = lambda m, d: next(checks) == 2 or real(m, d)
    obs, reward, terminated, _, info = env.step(acts[0])
    assert info["success"] and reward == 1.0 and terminated
    assert info["time"] == pytest.approx(3 * 0.8 + 0.3)
    np.testing.assert_array_equal(obs["ee_pos"][-1], u._frame(render=False)["ee_pos"])
    del u.task.success
    env.reset(seed=2004)
    u.embodiment.failure = lambda m, d: "stopped by the test" if d.time > 0.35 else None
    obs, reward, terminated, _, info = env.step(acts[1])
    assert info["failure"] == "stopped by the test" and terminated and reward == pytest.approx(0.0)
    assert info["time"] == pytest.approx(0.3) and info["controller"]["ticks"] == 18
    env.close()


def test_the_compiled_state_check_decides_as_numpy():
    from umiable_bench.action_kernels import STATE_NON_FINITE, STATE_OK, STATE_TOO_FAST, state_fault

    which = np.array([0, 1, 3])
    quiet = np.zeros(8, np.int64)
    q, v = np.zeros(5), np.array([0.5, -2.0, 1.0])
    assert state_fault(quiet, which, q, v, 10.0) == (STATE_OK, 2.0)
    assert state_fault(quiet, which, q, v, 1.5) == (STATE_TOO_FAST, 2.0)
    fired = quiet.copy()
    fired[3] = 1
    assert state_fault(fired, which, q, v, 10.0)[0] == 3  # 1 + its index in ``which``
    assert state_fault(quiet + (np.arange(8) == 2), which, q, v, 10.0)[0] == STATE_OK  # not watched
    for bad in (np.nan, np.inf, -np.inf):
        assert state_fault(quiet, which, np.array([0.0, bad]), v, 10.0)[0] == STATE_NON_FINITE
        assert state_fault(quiet, which, q, np.array([0.0, bad]), 10.0)[0] == STATE_NON_FINITE


def test_an_explosion_ends_the_episode_as_unstable():
    env = UmiEnv("PickAndPlace", _ExplodingOracle())
    env.reset(seed=0)
    for _ in range(3):
        *_, terminated, _, info = env.step(hold_action())
        if terminated:
            break
    assert terminated and "unstable" in info["failure"]


# ---------------------------------------------------------------- strict inputs (step and tracking_cost)
def test_position_beyond_the_action_space_is_rejected(env):
    u = env.unwrapped
    a = hold_action()
    a[6, 1] = 5.0  # five metres: the action space says +-1 m
    with pytest.raises(ValueError, match=r"waypoint 6: position \[0.0, 5.0, 0.0\] m has y = 5 m, outside.*\[-1.0, 1.0\]"):
        env.step(a)
    a[6, 1] = -1.0001
    with pytest.raises(ValueError, match="waypoint 6.*y = -1 m"):
        u.validate_action(a)
    a[6, 1] = -1.0  # the bound itself is inside
    assert u.validate_action(a)[6, 1] == -1.0
    assert env.action_space.contains(a.astype(np.float32))
    batch = np.stack([hold_action(), hold_action()])
    batch[1, 6, 1] = 5.0
    with pytest.raises(ValueError, match=r"actions\[1\] waypoint 6: position .* y = 5 m"):
        u.tracking_cost(torch.tensor(batch))


def test_tracking_cost_validates_like_step(env):
    u = env.unwrapped
    good = torch.tensor(hold_action(0.04))[None].repeat(3, 1, 1)
    bad_rot = good.clone()
    bad_rot[2, 4, 3:9] = 0.0  # all-zero rot6d: step rejects it, so must the cost
    with pytest.raises(ValueError, match=r"rot6d\[2, 4\].*norm"):
        u.tracking_cost(bad_rot)
    with pytest.raises(ValueError, match=r"rot6d"):
        env.step(bad_rot[2].numpy())
    parallel = good.clone()
    parallel[0, 0, 3:9] = torch.tensor([1.0, 0, 0, 2.0, 0, 0])
    with pytest.raises(ValueError, match=r"rot6d\[0, 0\].*parallel"):
        u.tracking_cost(parallel)
    wide = good.clone()
    wide[1, 2, 9] = 0.5
    with pytest.raises(ValueError, match=r"gripper width 0.5000 m at actions\[1\] waypoint 2"):
        u.tracking_cost(wide)
    nan = good.clone()
    nan[0, 5, 1] = float("nan")
    with pytest.raises(ValueError, match=r"non-finite.*NaN.*actions\[0\] waypoint 5, column 1"):
        u.tracking_cost(nan)
    slightly = good.clone()
    slightly[:, :, 9] = 0.085  # within the clip margin: accepted, as by step
    assert torch.all(u.tracking_cost(slightly) == 0)


@pytest.mark.parametrize("dtype", [torch.int64, torch.int32, torch.bool, torch.complex64])
def test_tracking_cost_rejects_a_non_floating_tensor(env, dtype):
    with pytest.raises(TypeError, match=f"floating-point tensor.*{dtype}"):
        env.unwrapped.tracking_cost(torch.zeros(1, 16, 10, dtype=dtype))


def test_tracking_cost_accepts_float32_with_a_gradient(env):
    a = torch.tensor(hold_action(0.04), dtype=torch.float32)[None].requires_grad_(True)
    cost = env.unwrapped.tracking_cost(a)
    (g,) = torch.autograd.grad(cost.sum(), a)
    assert cost.dtype == torch.float32 and g.shape == a.shape


def test_tracking_cost_and_step_before_reset_are_runtime_errors():
    u = UmiEnv("PickAndPlace", "Oracle")
    with pytest.raises(RuntimeError, match=r"tracking_cost\(\) called before reset\(\)"):
        u.tracking_cost(torch.tensor(hold_action())[None])
    with pytest.raises(RuntimeError, match=r"step\(\) called before reset\(\)"):
        u.step(hold_action())
    u.reset(seed=0)
    assert u.tracking_cost(torch.tensor(hold_action())[None]).shape == (1,)
    u.close()


# ---------------------------------------------------------------- Gymnasium conventions
def _moving_action(k: int, width: float = 0.0) -> np.ndarray:
    a = hold_action(width)
    a[:, 0] = np.linspace(0.002, 0.03, 16) * (1 if k % 2 == 0 else -1)  # a few cm back and forth
    a[:, 2] = 0.004 * k
    return a


def test_spec_max_episode_steps_is_where_the_env_truncates():
    from umiable_bench.registry import max_episode_steps

    env = UmiEnv("PegInHole", "Oracle")  # the bare env: its own truncation, no TimeLimit
    assert env.max_episode_steps == max_episode_steps(50.0) == gym.spec("umiable/PegInHole-Oracle-v0").max_episode_steps
    env.reset(seed=0)
    steps, truncated = 0, False
    while not truncated:
        _, _, terminated, truncated, info = env.step(hold_action(0.0))
        assert not terminated
        steps += 1
    assert steps == 63 and info["time"] == pytest.approx(63 * 0.8)
    # through gym.make: TimeLimit and the env agree on the very step
    wrapped = gym.make("umiable/PegInHole-Oracle-v0")
    assert wrapped.spec.max_episode_steps == 63
    wrapped.reset(seed=0)
    flags = [wrapped.step(hold_action(0.0))[2:4] for _ in range(63)]
    assert flags[-1] == (False, True) and not any(t for _, t in flags[:-1])


def _same_step(x, y) -> None:
    (o1, r1, te1, tr1, i1), (o2, r2, te2, tr2, i2) = x, y
    assert o1.keys() == o2.keys()
    for k in o1:
        np.testing.assert_array_equal(o1[k], o2[k], err_msg=k)
    assert (r1, te1, tr1) == (r2, te2, tr2)
    for k in ("tracking_error", "tracking_error_max", "rotation_error", "time", "controller"):
        assert i1[k] == i2[k] or (i1[k] != i1[k] and i2[k] != i2[k]), k


@pytest.mark.parametrize("embodiment", ["Oracle", "UR10e", "UAM", "UAMDisturbed"])
def test_pickle_and_deepcopy_continue_exactly(embodiment):
    import copy
    import pickle

    env = gym.make(f"umiable/PegInHole-{embodiment}-v0")
    env.reset(seed=5)
    for k in range(2):
        env.step(_moving_action(k))
    copies = [pickle.loads(pickle.dumps(env)), copy.deepcopy(env)]
    for c in copies:
        assert c.unwrapped is not env.unwrapped and c.spec == env.spec
        np.testing.assert_array_equal(c.unwrapped.data.qpos, env.unwrapped.data.qpos)
    for k in range(2, 4):
        ref = env.step(_moving_action(k))
        for c in copies:
            _same_step(ref, c.step(_moving_action(k)))
    u = env.unwrapped
    for c in copies:
        cu = c.unwrapped
        np.testing.assert_array_equal(cu.data.qpos, u.data.qpos)
        np.testing.assert_array_equal(cu.data.qvel, u.data.qvel)
        assert cu.sim_time == u.sim_time and cu._steps == u._steps
    draws = [e.unwrapped.np_random.random() for e in [env, *copies]]
    assert draws[0] == draws[1] == draws[2]  # the RNG state came along
    for e in [env, *copies]:
        e.close()


def test_copies_of_a_fresh_an_unseeded_and_a_finished_env():
    import copy

    fresh = UmiEnv("PickAndPlace", "Oracle")
    c = copy.deepcopy(fresh)
    o1, _ = fresh.reset(seed=2)
    o2, _ = c.reset(seed=2)
    for k in o1:
        np.testing.assert_array_equal(o1[k], o2[k])
    # reset without a seed: the copy replays the draw from the same generator state
    fresh.reset()
    fresh.step(_moving_action(0))
    c = copy.deepcopy(fresh)
    _same_step(fresh.step(_moving_action(1)), c.step(_moving_action(1)))
    # a finished episode stays finished
    fresh.reset(seed=0)
    fresh.max_episode_steps = 1
    assert fresh.step(hold_action())[3]
    c = copy.deepcopy(fresh)
    with pytest.raises(RuntimeError, match="finished episode"):
        c.step(hold_action())


class _SlowOracle(Oracle):
    """An Oracle that follows its target a tenth of the way per tick (an unregistered class)."""

    name = "SlowOracle"

    def control(self, model, data, ref, t):
        target = data.mocap_pos[self._mocap_id].copy()
        status = super().control(model, data, ref, t)
        data.mocap_pos[self._mocap_id] = target + 0.1 * (data.mocap_pos[self._mocap_id] - target)
        return status


def test_copy_keeps_the_image_history_and_an_embodiment_instance():
    import copy

    env = UmiEnv("PickAndPlace", _SlowOracle(), obs_mode="rgb", image_size=32)
    env.reset(seed=1)
    obs, *_ = env.step(_moving_action(0))
    c = copy.deepcopy(env)  # rebuilt as _SlowOracle()
    assert type(c.embodiment) is _SlowOracle and c.embodiment is not env.embodiment
    np.testing.assert_array_equal(c._observation()["wrist_rgb"], obs["wrist_rgb"])
    _same_step(env.step(hold_action()), c.step(hold_action()))


def test_rgb_array_list_renders_every_frame_of_a_step():
    env = gym.make("umiable/PegInHole-Oracle-v0", render_mode="rgb_array_list", render_width=64,
                   render_height=48, render_fps=10)
    assert env.metadata["render_fps"] == 10
    env.reset(seed=0)
    first = env.render()
    assert len(first) == 1 and first[0].shape == (48, 64, 3) and first[0].dtype == np.uint8
    assert env.render() == []  # handed over once
    env.step(_moving_action(0))
    frames = env.render()
    assert len(frames) == 8  # 0.8 s at 10 fps: real speed at metadata["render_fps"]
    assert any(np.any(a != b) for a, b in zip(frames, frames[1:]))  # it moves
    env.close()
    still = gym.make("umiable/PegInHole-Oracle-v0", render_mode="rgb_array", render_width=64, render_height=48)
    assert still.metadata["render_fps"] == 1.25  # one picture per 0.8 s step
    still.reset(seed=0)
    assert still.render().shape == (48, 64, 3)
    still.close()
    with pytest.raises(ValueError, match="render_fps"):
        UmiEnv("PegInHole", "Oracle", render_fps=7)
    with pytest.raises(ValueError, match="render_mode"):
        UmiEnv("PegInHole", "Oracle", render_mode="human")
