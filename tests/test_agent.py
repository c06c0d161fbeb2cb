"""The agent interface: the registry, one episode driven by any agent, the replay agent."""
import gymnasium as gym
import numpy as np
import pytest

from conftest import hold_action
from umiable_bench import agent as agent_mod
from umiable_bench.agent import Agent, episode_record, make_agent, register_agent, run_episode


class HoldStill(Agent):
    """A user's agent: keeps the tcp where it is, the gripper as it is."""

    name = "hold_still"

    def __init__(self, width_offset: float = 0.0) -> None:
        self.width_offset = width_offset
        self.seeds: list[int] = []

    def reset(self, env, seed):
        self.seeds.append(seed)

    def act(self, obs, env):
        return hold_action(float(obs["gripper_width"][-1, 0]) + self.width_offset)


@pytest.fixture
def registered():
    register_agent("hold_still", HoldStill)
    yield
    agent_mod.AGENTS.pop("hold_still", None)


def test_registry_makes_agents_by_name(registered):
    assert agent_mod.agent_names()[:1] == ["replay"] and "hold_still" in agent_mod.agent_names()
    a = make_agent("hold_still", width_offset=0.001)
    assert isinstance(a, HoldStill) and a.width_offset == 0.001
    with pytest.raises(ValueError, match="unknown agent 'nope'; known agents: replay, .*hold_still"):
        make_agent("nope")
    with pytest.raises(ValueError, match="agent name"):
        register_agent("a b", HoldStill)
    with pytest.raises(ValueError, match="entry point"):
        register_agent("bad", "no colon here")
    register_agent("by_string", "test_agent:HoldStill")
    try:
        assert isinstance(make_agent("by_string"), HoldStill)
    finally:
        agent_mod.AGENTS.pop("by_string")


def test_run_episode_with_a_users_agent():
    env = gym.make("umiable/PegInHole-Oracle-v0")
    a = HoldStill()
    r = run_episode(env, a, seed=3, max_steps=2)
    # holding its measured width, the gripper no longer squeezes the peg, which slides out
    assert a.seeds == [3] and r.steps == 2 and not r.success and r.failure == "dropped the peg at 1.6 s"
    assert r.sim_time == pytest.approx(1.6) and r.time_to_success is None
    assert r.tracking_error_mean < 1e-3 and r.controller_fallbacks == 0
    assert r.policy_latency_mean > 0 and r.policy_latency_max >= r.policy_latency_mean
    rec = episode_record("PegInHole", "Oracle", 3, r)
    assert rec["seed"] == 3 and rec["success"] is False and rec["time_to_success"] is None
    # the batched form answers each env as the single one does
    obs, _ = env.reset(seed=3)
    batch = a.act_batch([obs, obs], [env, env])
    assert batch.shape == (2, 16, 10) and np.array_equal(batch[0], a.act(obs, env))
    with pytest.raises(ValueError, match="2 observations for 1 envs"):
        a.act_batch([obs, obs], [env])


def test_the_replay_agent_is_the_demonstration():
    env = gym.make("umiable/PegInHole-Oracle-v0")
    replay = make_agent("replay")
    with pytest.raises(RuntimeError, match="not reset"):
        replay.act({}, env)
    r = run_episode(env, replay, seed=0, record=True)
    assert r.success and r.time_to_success == r.sim_time and r.extras["strategy"]
    # one frame at t = 0, then one per executed waypoint (a success ends its step early)
    times = [f["time"] for f in r.frames]
    assert (r.steps - 1) * 8 + 1 < len(times) <= r.steps * 8 + 1
    np.testing.assert_allclose(times, 0.1 * np.arange(len(times)), atol=1e-9)


def test_the_leaderboard_evaluates_a_users_agent_in_worker_processes(registered, tmp_path):
    from umiable_bench.leaderboard.evaluate import evaluate, plan_jobs
    from umiable_bench.agent import TIMING_FIELDS

    jobs = plan_jobs(["hold_still"], ["PegInHole"], ["Oracle"], episodes=2)
    strip = lambda rs: sorted(({k: v for k, v in r.items() if k not in TIMING_FIELDS} for r in rs),  # noqa: E731
                              key=lambda r: r["seed"])
    one = evaluate(jobs, tmp_path / "one", workers=1, progress=False)
    two = evaluate(jobs, tmp_path / "two", workers=2, progress=False)
    assert strip(one) == strip(two) and [r["agent"] for r in one] == ["hold_still"] * 2
    assert all(not r["success"] and r["wall_time"] > 0 for r in one)
    with pytest.raises(ValueError, match="unknown agent 'nope'"):
        plan_jobs(["nope"], ["PegInHole"], ["Oracle"], episodes=1)


def test_an_agent_that_cannot_reach_the_workers_is_a_clear_error(tmp_path):
    from umiable_bench.leaderboard.evaluate import evaluate, plan_jobs

    register_agent("local", lambda: HoldStill())
    try:
        jobs = plan_jobs(["local"], ["PegInHole"], ["Oracle"], episodes=2)
        with pytest.raises(ValueError, match="cannot be sent to worker processes"):
            evaluate(jobs, tmp_path, workers=2, progress=False)
        assert len(evaluate(jobs, tmp_path / "serial", workers=1, progress=False)) == 2
    finally:
        agent_mod.AGENTS.pop("local")
