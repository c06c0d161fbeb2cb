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
