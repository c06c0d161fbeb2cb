"""The task x embodiment registry behind the Gymnasium ids ``umiable/<Task>-<Embodiment>-v0``.

A new embodiment is one class and one :func:`register_embodiment` call; every task pairs with
it automatically.
"""
from __future__ import annotations

from typing import Callable

import gymnasium as gym

NAMESPACE = "umiable"
VERSION = 0

TASKS: dict[str, Callable] = {}
EMBODIMENTS: dict[str, Callable] = {}


def env_id(task: str, embodiment: str) -> str:
    return f"{NAMESPACE}/{task}-{embodiment}-v{VERSION}"


def register_task(name: str, factory: Callable) -> None:
    TASKS[name] = factory
    for emb in EMBODIMENTS:
        _register(name, emb)


def register_embodiment(name: str, factory: Callable) -> None:
    EMBODIMENTS[name] = factory
    for task in TASKS:
        _register(task, name)


def _register(task: str, embodiment: str) -> None:
    i = env_id(task, embodiment)
    if i in gym.registry:
        return
    gym.register(id=i, entry_point="umiable_bench.env:UmiEnv",
                 kwargs={"task": task, "embodiment": embodiment}, disable_env_checker=False,
                 order_enforce=True)


def make_task(name: str):
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; known tasks: {sorted(TASKS)}")
    return TASKS[name]()


def make_embodiment(name: str):
    if name not in EMBODIMENTS:
        raise ValueError(f"unknown embodiment {name!r}; known embodiments: {sorted(EMBODIMENTS)}")
    return EMBODIMENTS[name]()


def env_ids() -> list[str]:
    """Every registered id, task-major."""
    return [env_id(t, e) for t in TASKS for e in EMBODIMENTS]


def make(task: str, embodiment: str, **kwargs) -> gym.Env:
    """``gym.make`` by names, with a clear error for an unknown task or embodiment."""
    make_task(task), make_embodiment(embodiment)  # validates both names
    return gym.make(env_id(task, embodiment), **kwargs)
