"""Agents: anything that drives an env episode, and the registry the leaderboard reads.

An agent is reset at the start of every episode, after the env (``agent.reset(env, seed)``,
with the seed the env was reset with), then asked for one ``(16, 10)`` action per env step
(``agent.act(obs, env)``: the observation the env returned and the env itself, so a policy
that needs the embodiment's ``tracking_cost``, as EADP does, can reach it).
``act_batch(observations, envs)`` answers a batch of envs at once; the default loops over
``act``, and a learned policy overrides it to run one network call for the whole batch.

Agents are looked up by name: the scripted demonstrator's open-loop replay (``replay``), the
diffusion baselines (``dp``, ``eadp``) and a user's own, registered with one call::

    from umiable_bench import agent

    class Still(agent.Agent):
        def act(self, obs, env):
            ...
    agent.register_agent("still", Still)

Factories may be classes, callables or ``"module:attr"`` strings (imported when an agent is
made), so registering costs nothing at import time.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np


class Agent:
    """Base class of an agent; subclasses implement :meth:`act` (and may override the rest)."""

    name: str = "agent"
    # True when one instance can run episodes in several envs at once: reset in each, asked
    # with act_batch for all of them, its per-episode state kept per env and describe(env)
    # taking the env. The evaluator's batch_envs steps such an agent's episodes in lockstep.
    multi_env: bool = False

    def prepare(self, task: str) -> dict[str, Any]:
        """Load and check what the agent needs to run ``task`` (a checkpoint, say), and raise,
        with a message that names what is wrong, if it cannot. The evaluator calls it on an
        instance of its own before any worker starts (so a bad checkpoint is one error, not an
        error row per episode), and each worker on the instance that plays the episodes before
        its first episode of ``task``. Returns fields that identify what it runs with
        (``{"checkpoint_sha": ...}``), which its records carry (from :meth:`describe`): records
        of the same agent with other values are refused as another version. The default
        checks nothing and returns ``{}``."""
        return {}

    def reset(self, env, seed: int) -> None:
        """Called once per episode, after ``env.reset(seed=seed)``."""

    def act(self, obs: dict[str, np.ndarray], env) -> np.ndarray:
        """The ``(16, 10)`` action for this observation of ``env``."""
        raise NotImplementedError

    def act_batch(self, observations: Sequence[dict[str, np.ndarray]], envs: Sequence) -> np.ndarray:
        """Actions ``(N, 16, 10)`` for ``N`` envs at once (the default asks one by one)."""
        if len(observations) != len(envs):
            raise ValueError(f"{len(observations)} observations for {len(envs)} envs")
        return np.stack([self.act(o, e) for o, e in zip(observations, envs)])

    def finished(self, env) -> bool:
        """True when the agent has nothing more to do this episode (the episode then ends
        before the time limit, e.g. a replayed demonstration that is over)."""
        return False

    def describe(self) -> dict[str, Any]:
        """Per-episode extras for the episode record (e.g. the demonstration's strategy); a
        ``multi_env`` agent's takes the env whose episode it describes, ``describe(env)``."""
        return {}

    def start_reference(self, env) -> tuple[np.ndarray, float]:
        """The tcp reference at ``t = 0`` (pose, width) for recorded frames: where it is."""
        u = env.unwrapped
        return u.embodiment.ee_pose(u.data), float(u.gripper.width(u.data))


AGENTS: dict[str, Callable[..., Agent] | str] = {}
# record fields that measure the machine, not the episode: they differ between runs of the
# same seed, everything else in a record is a function of the seed
TIMING_FIELDS = ("policy_latency_mean", "policy_latency_max", "wall_time")


def register_agent(name: str, factory: Callable[..., Agent] | str) -> None:
    """Register an agent under ``name``: a class, a callable or a ``"module:attr"`` string."""
    from umiable_bench import registry

    if not isinstance(name, str) or not name or any(c in name for c in "/, \t\n"):
        raise ValueError(f"an agent name must be a non-empty string without '/', ',' or spaces, got {name!r}")
    registry._check_factory(factory)
    AGENTS[name] = factory


def agent_names() -> list[str]:
    return list(AGENTS)


def make_agent(name: str, **kwargs) -> Agent:
    """A new agent by name, with ``kwargs`` passed to its factory."""
    if name not in AGENTS:
        raise ValueError(f"unknown agent {name!r}; known agents: {', '.join(AGENTS) or 'none'}")
    from umiable_bench import registry

    agent = registry.load(AGENTS[name])(**kwargs)
    if not hasattr(agent, "act") or not hasattr(agent, "reset"):
        raise TypeError(f"agent {name!r}: its factory made {agent!r}, which has no act/reset")
    return agent


@dataclass
class EpisodeResult:
    """What one episode gave: the leaderboard's record is built from it."""

    success: bool
    steps: int
    sim_time: float
    time_to_success: float | None
    tracking_error_mean: float  # m, tcp against the reference over every control tick
    tracking_error_max: float
    controller_fallbacks: int  # control ticks the controller did not solve normally
    policy_latency_mean: float  # s per act call
    policy_latency_max: float
    failure: str | None
    info: dict
    extras: dict = field(default_factory=dict)
    frames: list[dict] = field(default_factory=list)


class _Episode:
    """One episode in progress: reset at construction, then :meth:`step` with each action
    until :attr:`done`; :meth:`result` sums it up. :func:`run_episode` and
    :func:`run_episodes` share it, so an episode is counted the same way alone or in lockstep."""

    def __init__(self, env, agent: Agent, seed: int, *, record: bool, max_steps: int | None,
                 time_limit: float | None) -> None:
        self.env, self.agent, self.record = env, agent, record
        self.max_steps, self.time_limit = max_steps, time_limit
        u = env.unwrapped
        u.record_frames = record
        self.obs, self.info = env.reset(seed=seed)
        agent.reset(env, seed)
        self.frames: list[dict] = []
        if record:
            T_ref0, w_ref0 = agent.start_reference(env)
            self.frames.append({**{k: v[-1] for k, v in self.obs.items()}, "time": 0.0,
                                "ee_pose_world": u.embodiment.ee_pose(u.data), "ref_pose_world": T_ref0,
                                "ref_width": w_ref0})
        self.steps, self.t, self.done = 0, 0.0, False
        self.err_sum, self.err_n, self.err_max, self.fallbacks = 0.0, 0, 0.0, 0
        self.latencies: list[float] = []
        self.t_success: float | None = None

    def step(self, action: np.ndarray, latency: float) -> None:
        """Execute ``action`` (which took ``latency`` seconds to choose) and count it."""
        self.latencies.append(latency)
        self.obs, _, terminated, truncated, info = self.env.step(action)
        self.info = info
        self.steps += 1
        self.t = self.env.unwrapped.sim_time
        ctrl = info.get("controller", {})
        ticks = ctrl.get("ticks", 0)
        self.fallbacks += int(ctrl.get("non_ok_ticks", 0))
        if ticks and np.isfinite(info["tracking_error"]):
            self.err_sum += info["tracking_error"] * ticks
            self.err_n += ticks
            self.err_max = max(self.err_max, info["tracking_error_max"])
        if self.record:
            self.frames.extend(info.pop("frames"))
        if info.get("success") and self.t_success is None:
            self.t_success = self.t
        self.done = bool(terminated or truncated or self.agent.finished(self.env)
                         or (self.max_steps is not None and self.steps >= self.max_steps)
                         or (self.time_limit is not None and self.t >= self.time_limit - 1e-9))

    def result(self) -> EpisodeResult:
        info, lat = self.info, self.latencies
        # an agent that holds several envs at once says which one it describes
        extras = self.agent.describe(self.env) if getattr(self.agent, "multi_env", False) else self.agent.describe()
        return EpisodeResult(
            success=bool(info.get("success", False)), steps=self.steps, sim_time=self.t,
            time_to_success=self.t_success,
            tracking_error_mean=self.err_sum / self.err_n if self.err_n else float("nan"),
            tracking_error_max=self.err_max if self.err_n else float("nan"), controller_fallbacks=self.fallbacks,
            policy_latency_mean=float(np.mean(lat)) if lat else float("nan"),
            policy_latency_max=float(np.max(lat)) if lat else float("nan"),
            failure=_failure(info), info=info, extras=extras, frames=self.frames)


def _failure(info: dict) -> str | None:
    """Why an episode that did not succeed failed, its cause first: a carried object that fell
    out of the gripper (``dropped``) before what followed (the robot chasing it to the floor,
    or the time limit)."""
    failure = info.get("failure")
    if info.get("success") or info.get("dropped") is None:
        return failure
    return f"dropped the {info['dropped']} at {info['dropped_at']:.1f} s" + (f"; then {failure}" if failure else "")


def run_episode(env, agent: Agent, seed: int, *, record: bool = False, max_steps: int | None = None,
                time_limit: float | None = None) -> EpisodeResult:
    """Reset ``env`` with ``seed``, reset ``agent``, and step until the episode ends (success,
    failure, the time limit, ``max_steps``, ``time_limit`` seconds of sim time, or the
    agent saying it is finished). With ``record`` the env's per-waypoint frames are kept
    (the first one at ``t = 0``)."""
    ep = _Episode(env, agent, seed, record=record, max_steps=max_steps, time_limit=time_limit)
    while not ep.done:
        t0 = time.perf_counter()
        action = agent.act(ep.obs, env)
        ep.step(action, time.perf_counter() - t0)
    return ep.result()


def run_episodes(envs: Sequence, agent: Agent, seeds: Sequence[int], *, max_steps: int | None = None,
                 time_limit: float | None = None) -> list[EpisodeResult]:
    """Episodes of ``seeds`` in ``envs`` (one each), stepped in lockstep: each step asks the
    agent once, with :meth:`Agent.act_batch`, for every env whose episode is still running,
    in the order given; an episode that ends leaves the batch. Every env is reset (and the
    agent reset in it) before the first step, so the agent must hold several envs at once
    (``multi_env``). Each episode is counted as :func:`run_episode` counts it; its
    ``policy_latency`` is that of the batched calls it took part in.

    An episode's outcome is a function of its seed and its batch-mates (the seeds, in order):
    a batched network call rounds differently from one env's call."""
    if len(envs) != len(seeds):
        raise ValueError(f"{len(seeds)} seeds for {len(envs)} envs")
    if len({id(e.unwrapped) for e in envs}) != len(envs):
        raise ValueError("each episode of a lockstep batch needs its own env; the same env was given twice")
    if len(envs) > 1 and not getattr(agent, "multi_env", False):
        raise ValueError(f"{agent!r} cannot hold several envs at once (its multi_env is not True); "
                         "run its episodes one at a time")
    eps = [_Episode(e, agent, s, record=False, max_steps=max_steps, time_limit=time_limit)
           for e, s in zip(envs, seeds)]
    while live := [ep for ep in eps if not ep.done]:
        t0 = time.perf_counter()
        actions = agent.act_batch([ep.obs for ep in live], [ep.env for ep in live])
        latency = time.perf_counter() - t0
        if len(actions) != len(live):
            raise ValueError(f"{agent!r}.act_batch returned {len(actions)} actions for {len(live)} envs")
        for ep, a in zip(live, actions):
            ep.step(a, latency)
    return [ep.result() for ep in eps]


def episode_record(task: str, embodiment: str, seed: int, r: EpisodeResult) -> dict:
    """The flat, JSON-able record of one episode (the leaderboard's row)."""
    def num(x):
        return None if x is None or not np.isfinite(x) else float(x)

    return {"task": task, "embodiment": embodiment, "seed": int(seed), "success": bool(r.success),
            "sim_time": float(r.sim_time), "time_to_success": num(r.time_to_success),
            "tracking_error_mean": num(r.tracking_error_mean), "tracking_error_max": num(r.tracking_error_max),
            "controller_fallbacks": int(r.controller_fallbacks), "policy_latency_mean": num(r.policy_latency_mean),
            "policy_latency_max": num(r.policy_latency_max), "failure": r.failure or "",
            "dropped_at": num(r.info.get("dropped_at")),
            **({"stages": {k: num(v) for k, v in r.info["stages"].items()}} if r.info.get("stages") else {}),
            **{k: v for k, v in r.extras.items() if isinstance(v, (str, int, float, bool))}}


register_agent("replay", "umiable_bench.tasks.demonstrator:ReplayAgent")
register_agent("dp", "umiable_bench.baselines.policy:DPAgent")
register_agent("eadp", "umiable_bench.baselines.policy:EADPAgent")
register_agent("eadp_refine", "umiable_bench.baselines.policy:RefineAgent")
register_agent("dp_ranked", "umiable_bench.baselines.policy:RankedAgent")
