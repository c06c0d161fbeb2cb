"""The task x embodiment registry behind the Gymnasium ids ``umiable/<Task>-<Embodiment>-v0``.

A new embodiment is one class and one :func:`register_embodiment` call; every task pairs with
it automatically. A factory is a class or any callable returning a fresh instance, or an
entry point ``"package.module:Attr"`` that is imported only when an instance is first made:
the built-in tasks and embodiments are registered that way, so ``import umiable_bench``
imports neither MuJoCo nor the controllers' stacks (torch, Pinocchio, numba, ProxSuite).

:data:`TASKS` and :data:`EMBODIMENTS` map the registered names (in registration order) to
their factories as given; :func:`load` resolves one. Each id carries
``max_episode_steps`` from its task's time limit (:func:`max_episode_steps`), so ``gym.make``
wraps it in ``TimeLimit`` and Gymnasium tooling sees the limit; the env truncates at the same
step by itself.
"""
from __future__ import annotations

import importlib
import math
import re
from typing import Any, Callable, Union

import gymnasium as gym

NAMESPACE = "umiable"
VERSION = 0
# Simulated seconds per env step: the 8 executed waypoints at 10 Hz (env.ACTION_HORIZON *
# reference.POLICY_DT, which import torch; tests/test_registry.py holds the three equal).
STEP_DURATION = 0.8
_TIME_EPS = 1e-9  # as the env's own truncation test

Factory = Union[str, Callable[[], Any]]
TASKS: dict[str, Factory] = {}
EMBODIMENTS: dict[str, Factory] = {}
TIME_LIMITS: dict[str, float] = {}  # task name -> time limit (s)

_loaded: dict[str, Any] = {}
_ENTRY_POINT = re.compile(r"[A-Za-z_][\w.]*:[A-Za-z_][\w.]*")


def env_id(task: str, embodiment: str) -> str:
    return f"{NAMESPACE}/{task}-{embodiment}-v{VERSION}"


def load(factory: Factory) -> Callable[[], Any]:
    """The callable behind a factory: itself, or the object an entry point names
    (``"pkg.module:Attr"``, ``Attr`` may be dotted), imported on first use."""
    if not isinstance(factory, str):
        return factory
    if factory not in _loaded:
        _check_factory(factory)
        module, _, attr = factory.partition(":")
        obj: Any = importlib.import_module(module)
        for part in attr.split("."):
            try:
                obj = getattr(obj, part)
            except AttributeError:
                raise ImportError(f"entry point {factory!r}: module {module!r} has no {attr!r}") from None
        if not callable(obj):
            raise TypeError(f"entry point {factory!r} names a {type(obj).__name__}, not a class or callable")
        _loaded[factory] = obj
    return _loaded[factory]


def max_episode_steps(time_limit: float) -> int:
    """Env steps in an episode of ``time_limit`` seconds: the env truncates after the first
    step that ends at or past the limit (``ceil(time_limit / 0.8 s)``)."""
    if not (isinstance(time_limit, (int, float)) and math.isfinite(time_limit) and time_limit > 0):
        raise ValueError(f"time limit must be a positive number of seconds, got {time_limit!r}")
    return max(1, math.ceil((time_limit - _TIME_EPS) / STEP_DURATION))


def _check_name(kind: str, name: str) -> None:
    if not isinstance(name, str) or not name or any(c in name for c in "/, \t\n"):
        raise ValueError(f"{kind} name must be a non-empty string without '/', ',' or spaces "
                         f"(it goes into the env id), got {name!r}")


def _check_factory(factory: Factory) -> None:
    if isinstance(factory, str):
        if not _ENTRY_POINT.fullmatch(factory):
            raise ValueError(f"entry point {factory!r} is not of the form 'package.module:Attr'")
    elif not callable(factory):
        raise TypeError(f"factory must be a class, a callable or a 'module:Attr' string, got {factory!r}")


def register_task(name: str, factory: Factory, *, time_limit: float | None = None) -> None:
    """Register a task. Its time limit sets the ids' ``max_episode_steps``: give it as
    ``time_limit`` to keep an entry point unimported, else it is read from the factory's
    ``time_limit`` attribute (importing an entry point)."""
    _check_name("task", name)
    _check_factory(factory)
    if time_limit is None:
        time_limit = getattr(load(factory), "time_limit", None)
        if time_limit is None:
            raise ValueError(f"task {name!r}: give time_limit=..., its factory has no time_limit attribute")
    max_episode_steps(time_limit)  # validates
    TASKS[name] = factory
    TIME_LIMITS[name] = float(time_limit)
    for emb in EMBODIMENTS:
        _register(name, emb)


def register_embodiment(name: str, factory: Factory) -> None:
    """Register an embodiment (a class, a callable or a ``"module:Attr"`` entry point)."""
    _check_name("embodiment", name)
    _check_factory(factory)
    EMBODIMENTS[name] = factory
    for task in TASKS:
        _register(task, name)


def _register(task: str, embodiment: str) -> None:
    i = env_id(task, embodiment)
    steps = max_episode_steps(TIME_LIMITS[task])
    spec = gym.registry.get(i)
    if spec is not None and spec.max_episode_steps == steps:
        return
    if spec is not None:  # re-registered with another time limit
        del gym.registry[i]
    gym.register(id=i, entry_point="umiable_bench.env:UmiEnv",
                 kwargs={"task": task, "embodiment": embodiment}, max_episode_steps=steps,
                 disable_env_checker=False, order_enforce=True)


def _known(kind: str, name: str, names: dict) -> None:
    if name not in names:
        raise ValueError(f"unknown {kind} {name!r}; known {kind}s: {sorted(names)}")


def task_class(name: str):
    """The task's class (or factory), importing its module if needed."""
    _known("task", name, TASKS)
    return load(TASKS[name])


def embodiment_class(name: str):
    """The embodiment's class (or factory), importing its module if needed."""
    _known("embodiment", name, EMBODIMENTS)
    return load(EMBODIMENTS[name])


def make_task(name: str, **kwargs):
    return task_class(name)(**kwargs)


def make_embodiment(name: str, **kwargs):
    return embodiment_class(name)(**kwargs)


def env_ids() -> list[str]:
    """Every registered id, task-major."""
    return [env_id(t, e) for t in TASKS for e in EMBODIMENTS]


def make(task: str, embodiment: str, **kwargs) -> gym.Env:
    """``gym.make`` by names, with a clear error for an unknown task or embodiment."""
    _known("task", task, TASKS)
    _known("embodiment", embodiment, EMBODIMENTS)
    return gym.make(env_id(task, embodiment), **kwargs)
