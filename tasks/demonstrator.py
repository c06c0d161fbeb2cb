"""The scripted demonstrator: a stand-in for a person with the handheld UMI gripper.

It plans, from the privileged initial state, a sequence of minimum-jerk segments at human
speeds (peak 0.3-0.8 m/s in free space, slower in contact, as a person slows down when
pushing or inserting), with randomised timing and pauses, a smooth hand jitter (a few
low-frequency sinusoids, about a millimetre), and one of several strategies per task chosen
at random (:mod:`umiable_bench.tasks.plans`). It is the ``replay`` agent
(:class:`ReplayAgent`): played on the Oracle through the ordinary env API, the recorded EE
trajectory is the demonstration; replayed open loop on another embodiment it measures the
embodiment gap.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import umiable_bench.tasks.plans  # noqa: F401  (registers the strategies)
from umiable_bench.agent import Agent, run_episode
from umiable_bench.tasks.plan import (CONTACT_SPEED, FREE_SPEED, MIN_SEGMENT, PEAK_ANGULAR_SPEED,  # noqa: F401
                                      PLANNERS, Plan, action_from_plan, min_jerk, planner)
from umiable_bench.tasks.perturb import DemoStyle, PerturbedPlan, add_via_points, style_rng


class ReplayAgent(Agent):
    """The scripted demonstration of the episode's seed, played open loop: each step's action
    is the next 16 planned waypoints relative to the tcp now. The episode ends
    ``extra_time`` seconds after the plan (or at success, failure or the time limit).

    ``style`` (a :class:`~umiable_bench.tasks.perturb.DemoStyle`; default ``clean``, the
    ``replay`` agent of the leaderboard) is how the hand departs from the plan while recording:
    with ``dart`` the actions are :attr:`executed`'s, the plan plus a smooth random offset, and
    :attr:`plan` (with its via-points) stays the label."""

    name = "replay"

    def __init__(self, extra_time: float = 3.0, style: DemoStyle | None = None) -> None:
        self.extra_time = float(extra_time)
        self.style = DemoStyle("clean") if style is None else style
        self.plan: Plan | None = None
        self.executed: Plan | PerturbedPlan | None = None

    def reset(self, env, seed: int) -> None:
        self.plan = make_plan(env.unwrapped, np.random.default_rng([seed, 7919]))
        self.executed = self.plan
        if self.style.perturbs:
            rng = style_rng(seed)
            add_via_points(self.plan, rng, self.style.via)
            self.executed = PerturbedPlan(self.plan, self.style, rng)

    def _plan(self) -> Plan:
        if self.plan is None:
            raise RuntimeError("the replay agent was not reset for this episode: call reset(env, seed) first")
        return self.plan

    def act(self, obs, env) -> np.ndarray:
        u = env.unwrapped
        self._plan()
        # the plan's targets are in the world: expressed from the pose the env anchors the action at
        return action_from_plan(self.executed, u.sim_time, u.anchor_pose())

    def finished(self, env) -> bool:
        return env.unwrapped.sim_time > self._plan().duration + self.extra_time

    def describe(self) -> dict:
        return {"strategy": self._plan().strategy}

    def start_reference(self, env):
        self._plan()
        return self.executed.sample(0.0)


@dataclass
class DemoResult:
    success: bool
    strategy: str
    steps: int
    sim_time: float
    frames: list[dict]
    info: dict
    tracking_error_mean: float = float("nan")  # m, tcp vs reference over every control tick
    tracking_error_max: float = float("nan")
    failure: str | None = None


def run_demo(env, seed: int, *, extra_time: float = 3.0, record: bool = True) -> DemoResult:
    """Reset ``env`` (an Oracle env, or any embodiment for open-loop replay) with ``seed``, plan
    a demonstration from the initial state and play it until success, plan end + ``extra_time``
    or the task's time limit."""
    r = run_episode(env, ReplayAgent(extra_time), seed, record=record)
    return DemoResult(r.success, r.extras["strategy"], r.steps, r.sim_time, r.frames, r.info,
                      r.tracking_error_mean, r.tracking_error_max, r.failure)


def make_plan(u, rng: np.random.Generator) -> Plan:
    fn = PLANNERS.get(u.task.name)
    if fn is None:
        raise ValueError(f"no scripted demonstrator for task {u.task.name!r}; known: {sorted(PLANNERS)}")
    return fn(u.task, u.model, u.data, u.embodiment.ee_pose(u.data), u.gripper.width(u.data), rng)
