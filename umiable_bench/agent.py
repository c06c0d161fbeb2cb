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
        """Per-episode extras for the episode record (e.g. the demonstration's strategy)."""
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


def run_episode(env, agent: Agent, seed: int, *, record: bool = False, max_steps: int | None = None,
                time_limit: float | None = None) -> EpisodeResult:
    """Reset ``env`` with ``seed``, reset ``agent``, and step until the episode ends (success,
    failure, the time limit, ``max_steps``, ``time_limit`` seconds of sim time, or the
    agent saying it is finished). With ``record`` the env's per-waypoint frames are kept
    (the first one at ``t = 0``)."""
    u = env.unwrapped
    u.record_frames = record
    obs, info = env.reset(seed=seed)
    agent.reset(env, seed)
    frames: list[dict] = []
    if record:
        T_ref0, w_ref0 = agent.start_reference(env)
        frames.append({**{k: v[-1] for k, v in obs.items()}, "time": 0.0,
                       "ee_pose_world": u.embodiment.ee_pose(u.data), "ref_pose_world": T_ref0,
                       "ref_width": w_ref0})
    steps, t = 0, 0.0
    terminated = truncated = False
    err_sum, err_n, err_max, fallbacks = 0.0, 0, 0.0, 0
    latencies: list[float] = []
    t_success = None
    while not (terminated or truncated):
        t0 = time.perf_counter()
        action = agent.act(obs, env)
        latencies.append(time.perf_counter() - t0)
        obs, reward, terminated, truncated, info = env.step(action)
        steps += 1
        t = u.sim_time
        ctrl = info.get("controller", {})
        ticks = ctrl.get("ticks", 0)
        fallbacks += int(ctrl.get("non_ok_ticks", 0))
        if ticks and np.isfinite(info["tracking_error"]):
            err_sum += info["tracking_error"] * ticks
            err_n += ticks
            err_max = max(err_max, info["tracking_error_max"])
        if record:
            frames.extend(info.pop("frames"))
        if info.get("success") and t_success is None:
            t_success = t
        if agent.finished(env) or (max_steps is not None and steps >= max_steps) or \
                (time_limit is not None and t >= time_limit - 1e-9):
            break
    return EpisodeResult(
        success=bool(info.get("success", False)), steps=steps, sim_time=t, time_to_success=t_success,
        tracking_error_mean=err_sum / err_n if err_n else float("nan"),
        tracking_error_max=err_max if err_n else float("nan"), controller_fallbacks=fallbacks,
        policy_latency_mean=float(np.mean(latencies)) if latencies else float("nan"),
        policy_latency_max=float(np.max(latencies)) if latencies else float("nan"),
        failure=info.get("failure"), info=info, extras=agent.describe(), frames=frames)


def episode_record(task: str, embodiment: str, seed: int, r: EpisodeResult) -> dict:
    """The flat, JSON-able record of one episode (the leaderboard's row)."""
    def num(x):
        return None if x is None or not np.isfinite(x) else float(x)

    return {"task": task, "embodiment": embodiment, "seed": int(seed), "success": bool(r.success),
            "sim_time": float(r.sim_time), "time_to_success": num(r.time_to_success),
            "tracking_error_mean": num(r.tracking_error_mean), "tracking_error_max": num(r.tracking_error_max),
            "controller_fallbacks": int(r.controller_fallbacks), "policy_latency_mean": num(r.policy_latency_mean),
            "policy_latency_max": num(r.policy_latency_max), "failure": r.failure or "",
            **{k: v for k, v in r.extras.items() if isinstance(v, (str, int, float, bool))}}


register_agent("replay", "umiable_bench.tasks.demonstrator:ReplayAgent")
register_agent("dp", "umiable_bench.baselines.policy:DPAgent")
register_agent("eadp", "umiable_bench.baselines.policy:EADPAgent")
