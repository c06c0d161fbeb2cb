"""Each task's success test: a hand-built success state is detected, near misses are not."""
import gymnasium as gym
import mujoco
import numpy as np
import pytest

from umiable_bench.tasks import open_and_retrieve as oar
from umiable_bench.tasks import peg_in_hole as pih
from umiable_bench.tasks import pick_and_place as pnp
from umiable_bench.tasks import rotate_valve as rv


def _env(task):
    env = gym.make(f"umiable/{task}-Oracle-v0")
    env.reset(seed=0)
    u = env.unwrapped
    return u, u.model, u.data


def _park_gripper(u, z=1.4):
    """Move the free-flying gripper out of the way (high above the table)."""
    qa = u.embodiment._qadr
    u.data.qpos[qa:qa + 3] = [-0.3, 0.0, z]


def _set_free(data, qadr, dadr, pos, quat=(1, 0, 0, 0), vel=(0, 0, 0)):
    data.qpos[qadr:qadr + 3] = pos
    data.qpos[qadr + 3:qadr + 7] = quat
    data.qvel[dadr:dadr + 6] = 0
    data.qvel[dadr:dadr + 3] = vel


def _check(u, m, d):
    mujoco.mj_forward(m, d)
    return u.task.success(m, d)


def test_reset_state_is_not_success():
    for task in ("OpenAndRetrieve", "PegInHole", "RotateValve", "PickAndPlace"):
        u, m, d = _env(task)
        assert not u.task.success(m, d), task


def test_pick_and_place_success_and_near_misses():
    u, m, d = _env("PickAndPlace")
    t = u.task
    _park_gripper(u)
    b = t.bowl_center(d)
    z = b[2] + pnp.CAN_HALF_HEIGHT + 0.001
    _set_free(d, t.can_qadr, t.can_dadr, [b[0] + 0.03, b[1], z])
    assert _check(u, m, d)
    # outside the 7 cm radius: on the table beside the bowl
    _set_free(d, t.can_qadr, t.can_dadr, [b[0], b[1] + 0.2, u.task._top + pnp.CAN_HALF_HEIGHT])
    assert not _check(u, m, d)
    # inside the bowl but still moving
    _set_free(d, t.can_qadr, t.can_dadr, [b[0], b[1], z], vel=(0, 0, -0.3))
    assert not _check(u, m, d)
    # inside the bowl radius but hovering 10 cm above it
    _set_free(d, t.can_qadr, t.can_dadr, [b[0], b[1], z + 0.1])
    assert not _check(u, m, d)


def test_pick_and_place_held_can_is_not_placed():
    u, m, d = _env("PickAndPlace")
    t = u.task
    b = t.bowl_center(d)
    z = b[2] + pnp.CAN_HALF_HEIGHT + 0.001
    _set_free(d, t.can_qadr, t.can_dadr, [b[0], b[1], z])
    # put the gripper around the can, fingers closed on it (it penetrates: a contact)
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [b[0], b[1], z + 0.03]
    u.embodiment.reset(m, d, T, np.random.default_rng(0))
    u.gripper.set_width(d, 0.05)
    assert not _check(u, m, d)


def test_pick_and_place_success_in_turns_decides_as_the_conjunction_did():
    """``PickAndPlace.success`` takes its tests one after another, the contact scan last;
    against all five computed and joined (its form before, kept here) on random can poses
    and speeds around the bowl, with the gripper parked or closed round the can."""
    from umiable_bench.scene import in_contact

    u, m, d = _env("PickAndPlace")
    t = u.task
    rng = np.random.default_rng(11)
    b0 = t.bowl_center(d)
    hits = held = 0
    for n in range(400):
        off = rng.uniform(-0.1, 0.1, 3) * [1, 1, 0.6] + [0, 0, pnp.CAN_HALF_HEIGHT]
        vel = rng.normal(0, 0.04, 3) * (n % 2)
        q = rng.normal(size=4) * ([1, 0, 0, 1] if n % 3 else [1, 1, 1, 1])
        _set_free(d, t.can_qadr, t.can_dadr, b0 + off, q / np.linalg.norm(q), vel)
        if n % 4 == 0:  # the gripper closed round the can (a contact), else parked
            T = np.eye(4)
            T[:3, :3] = np.diag([1.0, -1.0, -1.0])
            T[:3, 3] = b0 + off + [0, 0, 0.03]
            u.embodiment.reset(m, d, T, rng)
            u.gripper.set_width(d, 0.05)
        else:
            _park_gripper(u)
        mujoco.mj_forward(m, d)
        c, b = d.xpos[t.can_body], t.bowl_center(d)
        was = bool(np.linalg.norm(c[:2] - b[:2]) <= pnp.SUCCESS_RADIUS
                   and c[2] - b[2] < pnp.CAN_HALF_HEIGHT + 0.02 and c[2] - b[2] > pnp.CAN_RADIUS - 0.01
                   and np.linalg.norm(d.qvel[t.can_dadr:t.can_dadr + 3]) < pnp.REST_SPEED
                   and not in_contact(m, d, t.gripper_geoms, [t.can_geom]))
        now = t.success(m, d)
        assert type(now) is bool and now == was, n
        hits += now
        held += n % 4 == 0 and in_contact(m, d, t.gripper_geoms, [t.can_geom])
    assert 0 < hits < 400 and held > 0


def test_peg_in_hole_success_and_near_misses():
    u, m, d = _env("PegInHole")
    t = u.task
    _park_gripper(u)
    top = t.hole_top(d)
    upright = (1, 0, 0, 0)
    def place_tip(x, y, z):
        _set_free(d, t.peg_qadr, t.peg_dadr, [x, y, z + pih.PEG_HALF_LENGTH], upright)
    place_tip(top[0], top[1], top[2] - 0.03)
    assert _check(u, m, d)
    place_tip(top[0] + 0.004, top[1] - 0.004, top[2] - 0.021)
    assert _check(u, m, d)
    place_tip(top[0], top[1], top[2] - 0.015)  # not deep enough
    assert not _check(u, m, d)
    place_tip(top[0] + 0.03, top[1], top[2] - 0.03)  # beside the hole
    assert not _check(u, m, d)


def test_peg_in_hole_success_in_scalars_decides_as_the_arrays_did():
    """``PegInHole.success`` in scalars against its array form (kept here), on random tilted
    pegs around the hole and on its edges (the tip exactly at a wall and at the depth)."""
    u, m, d = _env("PegInHole")
    t = u.task
    _park_gripper(u)
    rng = np.random.default_rng(5)
    top = t.hole_top(d)
    w, depth = pih.HOLE_HALF_WIDTH, pih.INSERT_DEPTH
    offsets = [rng.uniform(-2 * w, 2 * w, 3) * [1, 1, 2] for _ in range(300)]
    offsets += [np.array([sx * w, sy * w, -depth]) for sx in (-1, 0, 1) for sy in (-1, 0, 1)]
    hits = 0
    for off in offsets:
        q = rng.normal(size=4) * [1, 0.2, 0.2, 0.2]
        _set_free(d, t.peg_qadr, t.peg_dadr, top + off + [0, 0, pih.PEG_HALF_LENGTH], q / np.linalg.norm(q))
        mujoco.mj_forward(m, d)
        tip, hole = t.peg_tip(d), t.hole_top(d)
        was = bool(np.all(np.abs(tip[:2] - hole[:2]) <= w) and tip[2] <= hole[2] - depth)
        now = t.success(m, d)
        assert type(now) is bool and now == was, off
        hits += now
    assert 0 < hits < len(offsets)


def test_rotate_valve_success_and_near_misses():
    u, m, d = _env("RotateValve")
    t = u.task
    s = t.start_angle
    d.qpos[t.hinge_qadr] = s + np.pi + 0.01
    assert _check(u, m, d)
    d.qpos[t.hinge_qadr] = s + np.pi - 0.05
    assert not _check(u, m, d)
    d.qpos[t.hinge_qadr] = s - np.pi - 0.05  # the wrong way round
    assert not _check(u, m, d)
    # the target keypoint is where bar_end is at success
    d.qpos[t.hinge_qadr] = s + np.pi
    mujoco.mj_forward(m, d)
    kp = t.keypoints(m, d)
    np.testing.assert_allclose(kp[1], kp[2], atol=1e-9)


def test_open_and_retrieve_success_and_near_misses():
    u, m, d = _env("OpenAndRetrieve")
    t = u.task
    _park_gripper(u)
    top = t.cabinet_top(d)
    on_top = [top[0], top[1], top[2] + oar.CAN_HALF_HEIGHT + 0.001]
    d.qpos[t.door_qadr] = 0.3
    _set_free(d, t.can_qadr, t.can_dadr, on_top)
    assert _check(u, m, d)
    d.qpos[t.door_qadr] = 0.1  # can on top but the door barely open
    assert not _check(u, m, d)
    d.qpos[t.door_qadr] = 0.3
    inside = [top[0], top[1] - 0.1, u.task._top + oar.WALL + oar.CAN_HALF_HEIGHT]
    _set_free(d, t.can_qadr, t.can_dadr, inside)  # still in the cabinet
    assert not _check(u, m, d)
    _set_free(d, t.can_qadr, t.can_dadr, [top[0] - oar.CAB_HALF_DEPTH - 0.05, top[1], on_top[2]])
    assert not _check(u, m, d)  # beyond the front edge of the top


@pytest.mark.parametrize("task", ["OpenAndRetrieve", "PegInHole", "RotateValve", "PickAndPlace"])
def test_keypoints_shape_and_frame(task):
    u, m, d = _env(task)
    kp = u.task.keypoints(m, d)
    assert kp.shape == (u.task.n_keypoints, 3)
    obs = u._observation()
    T = u.embodiment.ee_pose(d)
    np.testing.assert_allclose(obs["keypoints"][-1], (kp - T[:3, 3]) @ T[:3, :3], atol=1e-5)


def test_peg_starts_in_the_gripper():
    u, m, d = _env("PegInHole")
    s = u.task.state_summary(m, d)
    assert s["peg_held"] == 1.0
    tip = u.task.peg_tip(d)
    tcp = u.embodiment.ee_pose(d)
    assert tip[2] < tcp[2, 3] - 0.02  # sticks out below the fingertips


# The authors' release (its ee_sim_env.py) draws, uniformly: PickAndPlace can and bowl each
# +-15 cm in x and in y; PegInHole the hole's wall y +-30 cm (x fixed); RotateValve the valve
# y +-15 cm and height over 10 cm (z 1.15-1.25, x fixed); OpenAndRetrieve the can +-5 cm in x
# and y. Full spans (max - min) in metres, per quantity a task's reset randomises:
RELEASE_SPANS = {
    "PickAndPlace": {"can_x": 0.3, "can_y": 0.3, "bowl_x": 0.3, "bowl_y": 0.3},
    "PegInHole": {"hole_x": 0.0, "hole_y": 0.6},
    "RotateValve": {"valve_x": 0.0, "valve_y": 0.3, "valve_height": 0.1},
    "OpenAndRetrieve": {"can_x": 0.1, "can_y": 0.1},
}


def _drawn(task, n=400, seed=0):
    """``n`` successive draws of the task's reset (no physics stepped): each randomised
    position, read back from the model and data."""
    u, m, d = _env(task)
    t = u.task
    rng = np.random.default_rng(seed)
    out = {k: [] for k in RELEASE_SPANS[task]}
    for _ in range(n):
        t.reset(m, d, rng)
        mujoco.mj_kinematics(m, d)
        if task == "PickAndPlace":
            c, b = d.qpos[t.can_qadr:t.can_qadr + 2], t.bowl_center(d)
            vals = {"can_x": c[0], "can_y": c[1], "bowl_x": b[0], "bowl_y": b[1]}
        elif task == "PegInHole":
            h = t.hole_top(d)
            vals = {"hole_x": h[0], "hole_y": h[1]}
        elif task == "RotateValve":
            h = t.hub(d)
            vals = {"valve_x": h[0], "valve_y": h[1], "valve_height": h[2] - t._top}
        else:
            c = d.qpos[t.can_qadr:t.can_qadr + 2]
            vals = {"can_x": c[0], "can_y": c[1]}
        for k, v in vals.items():
            out[k].append(float(v))
    return {k: np.array(v) for k, v in out.items()}


def test_declared_ranges_are_at_least_the_releases():
    assert pnp.PickAndPlace.randomisation >= 0.15
    assert pih.PegInHole.hole_range[1] >= 0.3
    assert rv.RotateValve.valve_range[1] >= 0.15
    assert rv.HEIGHT_RANGE[1] - rv.HEIGHT_RANGE[0] >= 0.1
    assert oar.OpenAndRetrieve.randomisation >= 0.05


@pytest.mark.parametrize("task", list(RELEASE_SPANS))
def test_randomisation_spans_at_least_the_releases(task):
    # 400 uniform draws leave less than 2.5% of a span uncovered at either end (p < 1e-4)
    for k, v in _drawn(task).items():
        span = RELEASE_SPANS[task][k]
        assert v.max() - v.min() >= 0.95 * span, (task, k, v.min(), v.max(), span)


def test_pick_and_place_can_and_bowl_never_overlap():
    t = pnp.PickAndPlace
    bowl_outer = pnp.BOWL_INNER_RADIUS + 0.012  # the wall segments' outer face
    assert pnp.MIN_SEPARATION > bowl_outer + pnp.CAN_RADIUS + 0.05  # room for a finger
    u, m, d = _env("PickAndPlace")
    rng = np.random.default_rng(1)
    pairs = np.array([np.r_[u.task.draw_positions(rng)] for _ in range(3000)])
    can, bowl = pairs[:, :2], pairs[:, 2:]
    dist = np.linalg.norm(can - bowl, axis=1)
    assert dist.min() >= pnp.MIN_SEPARATION
    assert dist.min() < pnp.MIN_SEPARATION + 0.01  # the constraint binds: draws are rejected
    # each still covers its whole +-15 cm box
    r = t.randomisation
    for xy, nominal in ((can, t.can_nominal), (bowl, t.bowl_nominal)):
        off = xy - nominal
        assert np.all(np.abs(off) <= r + 1e-12)
        assert np.all(off.min(axis=0) < -0.97 * r) and np.all(off.max(axis=0) > 0.97 * r)


def test_pick_and_place_draw_is_a_function_of_the_seed():
    u, m, d = _env("PickAndPlace")
    a = [np.r_[u.task.draw_positions(np.random.default_rng([s, 3]))] for s in range(50)]
    b = [np.r_[u.task.draw_positions(np.random.default_rng([s, 3]))] for s in range(50)]
    np.testing.assert_array_equal(a, b)
    # and through the env: the same seed, the same scene
    env = gym.make("umiable/PickAndPlace-Oracle-v0")
    t, data = env.unwrapped.task, env.unwrapped.data
    for seed in (0, 7):
        env.reset(seed=seed)
        can, bowl = t.can_pose(data)[:3, 3].copy(), t.bowl_center(data).copy()
        env.reset(seed=seed + 1)
        env.reset(seed=seed)
        np.testing.assert_array_equal(can, t.can_pose(data)[:3, 3])
        np.testing.assert_array_equal(bowl, t.bowl_center(data))


def test_pick_and_place_impossible_separation_is_a_clear_error(monkeypatch):
    u, m, d = _env("PickAndPlace")
    monkeypatch.setattr(pnp, "MIN_SEPARATION", 5.0)
    with pytest.raises(RuntimeError, match="apart"):
        u.task.draw_positions(np.random.default_rng(0))
