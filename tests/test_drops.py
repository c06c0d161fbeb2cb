"""A carried object that falls out of the closed gripper is named as the failure's cause, before
what followed; a release the policy commands is not a drop."""
import numpy as np

from conftest import hold_action
from umiable_bench.agent import _failure, make_agent
from umiable_bench.env import UmiEnv


def _held_can(seed=1000):
    """PickAndPlace on the Oracle, replayed until the can is held clear of the table."""
    env = UmiEnv("PickAndPlace", "Oracle")
    obs, _ = env.reset(seed=seed)
    agent = make_agent("replay")
    agent.reset(env, seed)
    for _ in range(60):
        obs, _, term, trunc, info = env.step(agent.act(obs, env))
        if env._drops.held_width is not None and info["can_height"] > 0.08:
            return env, info
        assert not (term or trunc)
    raise AssertionError("the replay never lifted the can")


def test_a_can_that_slips_from_the_closed_gripper_is_a_drop():
    env, _ = _held_can()
    t = env.sim_time
    qadr = env.task.can_qadr
    env.data.qpos[qadr:qadr + 3] += np.array([0.0, 0.0, -0.06])  # out of the fingers, as a slip would
    env.data.qvel[env.task.can_dadr:env.task.can_dadr + 6] = 0.0
    _, _, _, _, info = env.step(hold_action(float(env.gripper.width(env.data))))  # still closed
    assert info["dropped"] == "can" and info["dropped_at"] == env.sim_time > t
    _, _, _, _, later = env.step(hold_action(0.08))
    assert later["dropped_at"] == info["dropped_at"]  # the first drop is kept
    assert _failure({**later, "success": False, "failure": "UAM hit the floor"}) == \
        f"dropped the can at {info['dropped_at']:.1f} s; then UAM hit the floor"
    assert _failure({**later, "success": False}).startswith("dropped the can at")
    assert _failure({**later, "success": True}) is None


def test_a_commanded_release_and_a_replayed_episode_are_no_drop():
    env, _ = _held_can()
    _, _, _, _, info = env.step(hold_action(0.08))  # the policy opens the gripper
    env.step(hold_action(0.08))
    assert "dropped" not in info and env._drops.dropped_at is None
    for task in ("PickAndPlace", "PegInHole", "OpenAndRetrieve"):  # each replayed demonstration releases on purpose
        from umiable_bench.agent import run_episode

        r = run_episode(UmiEnv(task, "Oracle"), make_agent("replay"), 1001)
        assert r.success and "dropped" not in r.info, task


def test_an_episode_records_when_each_stage_of_its_task_was_first_reached():
    """OpenAndRetrieve's door: not open at the reset, open before the success, and the time it
    opened kept after; a task without stages has none in its info or record."""
    from umiable_bench.agent import episode_record, run_episode

    env = UmiEnv("OpenAndRetrieve", "Oracle")
    obs, _ = env.reset(seed=2003)
    assert env._stages.info() == {"stages": {"door_open": None}}
    r = run_episode(env, make_agent("replay"), 2003)
    rec = episode_record("OpenAndRetrieve", "Oracle", 2003, r)
    assert r.success and 0.0 < rec["stages"]["door_open"] < rec["time_to_success"]
    env = UmiEnv("PegInHole", "Oracle")
    obs, _ = env.reset(seed=2003)
    _, _, _, _, info = env.step(hold_action(float(obs["gripper_width"][-1, 0])))
    assert "stages" not in info
    assert "stages" not in episode_record("PegInHole", "Oracle", 2003, run_episode(env, make_agent("replay"), 2003))
