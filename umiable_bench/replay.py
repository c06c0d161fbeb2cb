"""Open-loop replay of the scripted demonstrations on any embodiment.

The demonstrator plans from the seeded initial state; the same seed gives the same props
and the same plan, so the plan played on the Oracle is the demonstration and the same plan
played on another embodiment is its open-loop replay. Success and EE tracking error measure
the embodiment gap with no learned policy in the loop.
"""
from __future__ import annotations

from typing import Iterable

import gymnasium as gym


def replay_episode(task: str, embodiment: str, seed: int, env: gym.Env | None = None) -> dict:
    """One replayed demonstration; returns a flat record."""
    from umiable_bench import registry
    from umiable_bench.agent import episode_record, make_agent, run_episode

    own = env is None
    env = env or gym.make(registry.env_id(task, embodiment))
    r = run_episode(env, make_agent("replay"), seed)
    if own:
        env.close()
    return episode_record(task, embodiment, seed, r)


def replay(task: str, embodiment: str, seeds: Iterable[int], progress: bool = True) -> list[dict]:
    from tqdm import tqdm

    from umiable_bench import registry

    registry.make_task(task), registry.make_embodiment(embodiment)
    env = gym.make(registry.env_id(task, embodiment))
    seeds = list(seeds)
    out = [replay_episode(task, embodiment, s, env)
           for s in tqdm(seeds, desc=f"replay {task}-{embodiment}", disable=not progress, unit="ep")]
    env.close()
    return out
