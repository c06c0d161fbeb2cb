"""The plan of an evaluation: its jobs (one episode each: agent and parameters, task,
embodiment, seed) and the units a worker runs (one episode, or a lockstep batch of a
``multi_env`` agent's consecutive seeds). See :mod:`umiable_bench.leaderboard.evaluate`."""
from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Iterable

# a lockstep-batched episode's record: the run's batch size and its batch's seeds, in order
BATCH_FIELD = "batch_envs"
BATCH_SEEDS_FIELD = "batch_seeds"


def _check_positive(name: str, value: Any) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}")


def params_key(params: Mapping[str, Any] | None) -> str:
    """The canonical text of an agent's keyword arguments (``""`` for none): part of a key."""
    if not params:
        return ""
    return json.dumps({k: params[k] for k in sorted(params)}, separators=(",", ":"))


@dataclass(frozen=True, order=True)
class Job:
    agent: str
    task: str
    embodiment: str
    seed: int
    params: str = ""  # params_key of the agent's keyword arguments
    anchor: str = ""  # anchor_key of the deployment's anchor (umiable_bench.anchor); "": the measured one

    @property
    def key(self) -> tuple:
        return (self.agent, self.params, self.task, self.embodiment, self.seed)

    @property
    def agent_params(self) -> dict[str, Any]:
        return json.loads(self.params) if self.params else {}

    @property
    def anchor_config(self) -> dict[str, Any]:
        """The anchor as records carry it (:meth:`umiable_bench.anchor.Anchor.config`)."""
        return json.loads(self.anchor) if self.anchor else {"kind": "measured"}

    @property
    def env_kwargs(self) -> dict[str, Any]:
        """The env's keyword arguments for this job's anchor (none for the measured one)."""
        from umiable_bench.anchor import env_kwargs

        return env_kwargs(self.anchor_config)


def anchor_key(anchor: Any) -> str:
    """The canonical text of an :class:`~umiable_bench.anchor.Anchor` (``""``: the measured one)."""
    return "" if anchor is None or anchor.measured else params_key(anchor.config())


def with_anchor(jobs: Iterable[Job], anchor: Any) -> list[Job]:
    """``jobs`` deployed under ``anchor``."""
    import dataclasses

    key = anchor_key(anchor)
    return [dataclasses.replace(j, anchor=key) for j in jobs]


def plan_jobs(agents: Iterable[str | tuple[str, Mapping[str, Any]]], tasks: Iterable[str],
              embodiments: Iterable[str], episodes: int, seed: int = 0) -> list[Job]:
    """Every (agent, task, embodiment, seed) episode. An agent is a registered name or a
    ``(name, params)`` pair, ``params`` its factory's keyword arguments (JSON values)."""
    from umiable_bench import registry

    _check_positive("episodes", episodes)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    specs = [(a, {}) if isinstance(a, str) else (a[0], dict(a[1])) for a in agents]
    tasks, embodiments = list(tasks), list(embodiments)
    from umiable_bench import agent as agent_mod

    for a, params in specs:
        if a not in agent_mod.AGENTS:
            raise ValueError(f"unknown agent {a!r}; known agents: {', '.join(agent_mod.agent_names())}")
        try:
            params_key(params)
        except TypeError as e:
            raise ValueError(f"agent {a!r}: its parameters {params!r} must be JSON values ({e})") from None
    for t in tasks:
        registry.make_task(t)
    for e in embodiments:
        registry.make_embodiment(e)
    return [Job(a, t, e, s, params_key(p)) for a, p in specs for t in tasks for e in embodiments
            for s in range(seed, seed + episodes)]


def _key(r: dict) -> tuple:
    return (r["agent"], params_key(r.get("agent_params")), r["task"], r["embodiment"], r["seed"])


@dataclass(frozen=True, order=True)
class Unit:
    """What one worker runs at a time: one episode (``batch_envs`` 1), or the episodes of a
    lockstep batch (``batch_envs`` > 1: the same agent, task and embodiment, consecutive
    seeds, at most ``batch_envs`` of them; see :func:`plan_units`). ``write``: the seeds whose
    records it gives (default all; a batch re-run for its composition has members already on
    disk, which run beside the others but are not written again)."""

    jobs: tuple[Job, ...]
    batch_envs: int = 1
    write: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if not self.write:
            object.__setattr__(self, "write", tuple(j.seed for j in self.jobs))

    def fields(self) -> dict[str, Any]:
        """What a batched record says of its batch: the run's batch size and its batch-mates."""
        if self.batch_envs == 1:
            return {}
        return {BATCH_FIELD: self.batch_envs, BATCH_SEEDS_FIELD: [j.seed for j in self.jobs]}


def multi_env(agent: str) -> bool:
    """Whether the registered agent ``agent`` can hold several envs at once (its factory's
    ``multi_env``; a factory that is a plain function cannot say, so it is taken as no)."""
    from umiable_bench import agent as agent_mod
    from umiable_bench import registry

    return bool(getattr(registry.load(agent_mod.AGENTS[agent]), "multi_env", False))


def plan_units(jobs: list[Job], batch_envs: int = 1, records: Iterable[dict] = ()) -> list[Unit]:
    """Units for the planned ``jobs`` that have no record in ``records`` yet.

    With ``batch_envs`` 1, or for an agent that cannot hold several envs (:func:`multi_env`),
    each such job is its own unit. Otherwise the planned jobs of one (agent, params, task,
    embodiment), by seed, are cut into batches of ``batch_envs`` consecutive ones (the last may
    be shorter), from the whole plan, so that a seed's batch is the one a fresh run of the same
    command gives it; a batch with a job left to do runs whole, writing only the jobs left.
    But a job whose seed a record lists among its batch's seeds (a batch part-written when a
    run was killed, or cut by another plan) runs in that recorded batch again, so that its
    episode is the one its batch-mates' records were made beside."""
    _check_positive("batch_envs", batch_envs)
    records = list(records)
    done = {_key(r) for r in records}
    groups: dict[tuple, list[Job]] = {}
    for j in sorted(set(jobs)):
        groups.setdefault(j.key[:4], []).append(j)
    recorded: dict[tuple, dict[int, tuple[tuple[int, ...], int]]] = {}
    for r in records:
        if BATCH_SEEDS_FIELD in r:
            comp = (tuple(r[BATCH_SEEDS_FIELD]), int(r.get(BATCH_FIELD, batch_envs)))
            for seed in comp[0]:
                recorded.setdefault(_key(r)[:4], {}).setdefault(seed, comp)
    units: list[Unit] = []
    for (agent, params, task, emb), group in groups.items():
        todo = [j for j in group if j.key not in done]
        if not todo:
            continue
        if batch_envs == 1 or not multi_env(agent):
            units += [Unit((j,)) for j in todo]
            continue
        again = recorded.get((agent, params, task, emb), {})
        writes: dict[tuple, list[int]] = {}
        for j in todo:
            if j.seed in again:
                writes.setdefault(again[j.seed], []).append(j.seed)
        rest = {j.seed for j in todo if j.seed not in again}
        for i in range(0, len(group), batch_envs):
            chunk = tuple(j.seed for j in group[i:i + batch_envs])
            if left := [s for s in chunk if s in rest]:
                writes[(chunk, batch_envs)] = left
        units += [Unit(tuple(Job(agent, task, emb, s, params) for s in comp), n, tuple(w))
                  for (comp, n), w in writes.items()]
    return sorted(units)

