"""Parallel, resumable evaluation: every (agent, task, embodiment, seed) episode once.

Each finished episode is appended to ``episodes.jsonl`` as one line and fsync'ed, by the
parent process only. A run that is killed loses at most the episodes in flight (they were
never written) and a restart skips every episode already on disk, so nothing is lost or
repeated; a torn last line from a kill mid-write (no newline after it) is cut off on resume,
with a warning, and its episode is run again.

Every record carries :mod:`umiable_bench.provenance`'s fields (package version, git commit
and dirty flag, configuration hash of its task and embodiment). A run over a file with
records from another version (package version, commit or configuration hash differ) raises
:class:`VersionMismatchError` naming both, unless told to mix (``allow_mixed``) or to start
fresh (:func:`start_fresh` moves the old file aside; nothing is deleted). A run with nothing
left to do adds nothing, so it reads the records as they are, of whatever version (a report
made again by newer code; each record still says which code made it). A line in the middle
that is not a JSON record with the :data:`REQUIRED_FIELDS` is an :class:`EpisodesFileError`
naming the file and the line; the file is then left exactly as it is.

Agents are looked up in :mod:`umiable_bench.agent`'s registry (``replay``, the open-loop
replay of the scripted demonstrations, ``dp``, ``eadp`` and any agent registered there), with
keyword arguments (``params``, e.g. EADP's ``guidance_scale``) that are part of an episode's
identity: ``eadp`` at lambda 1 and at lambda 2 are different episodes of the same seed. Each
worker makes an agent once per (agent, params, task, embodiment) and reuses it, with its
env, for every episode.

Faults: an episode that raises, or whose worker process dies (a segfault, the OOM killer), is
run once more; the second time, alone in its pool so that a death is its own. If it fails
again it is written as an error row (``success`` null, ``error`` the reason): never dropped,
never counted as a success or a failure of the policy, shown in the report, and not run again
on resume (pass ``--fresh`` to start over).

Batching (``batch_envs``, ``--batch-envs N``; off by default): a worker steps up to N
episodes of a ``multi_env`` agent (``dp``, ``eadp``) together, one batched policy call per
step, which answers N envs in much less than N calls' time. A float32 network call rounds
differently with other rows beside it, so a batched episode is a function of its seed *and
its batch's seeds*: they are cut deterministically from the planned seeds and written in
each record (``batch_envs``, ``batch_seeds``); a batch part-written when a run was killed is
run again whole, writing only its missing records. A file holds one batch size per agent.
A batch that fails twice is split into its episodes, each retried on its own.
"""
from __future__ import annotations

import json
import multiprocessing as mp
import os
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from collections.abc import Mapping
from typing import Any, Iterable, Iterator

from umiable_bench.signals import Interrupted, SignalHandlers

EPISODES_FILE = "episodes.jsonl"
# what a record needs to be resumed from and reported (the provenance fields are checked
# separately: a record without them is from another version, not a broken line)
REQUIRED_FIELDS = ("agent", "task", "embodiment", "seed", "success", "tracking_error_mean",
                   "tracking_error_max")
# an episode that failed twice: success is null and ``error`` says why
ERROR_FIELD = "error"
# a lockstep-batched episode's record: the run's batch size and its batch's seeds, in order
BATCH_FIELD = "batch_envs"
BATCH_SEEDS_FIELD = "batch_seeds"
RETRIES = 1
_FIELD_TYPES = {"agent": (str,), "task": (str,), "embodiment": (str,), "seed": (int,), "success": (bool, type(None)),
                "tracking_error_mean": (int, float, type(None)), "tracking_error_max": (int, float, type(None))}

_JSON_NAME = {str: "a string", int: "an integer", bool: "true or false", float: "a number", type(None): "null"}


class EpisodesFileError(ValueError):
    """A line of an episodes file that is not a valid record (the message names file and line)."""


class VersionMismatchError(RuntimeError):
    """The episodes file holds records made by another version of the code or configuration."""


class PreflightError(ValueError):
    """An agent that cannot run a task, found before the first episode (it cannot be made
    with its parameters, or its checkpoint does not load); one line naming the agent, the
    task and why."""


class TornLineWarning(UserWarning):
    """An episodes file ends in an unterminated, unreadable line (a writer killed mid-line)."""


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

    @property
    def key(self) -> tuple:
        return (self.agent, self.params, self.task, self.embodiment, self.seed)

    @property
    def agent_params(self) -> dict[str, Any]:
        return json.loads(self.params) if self.params else {}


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


def _parse(path: Path, lineno: int, line: bytes) -> dict:
    def bad(why: str) -> EpisodesFileError:
        text = line.decode("utf-8", "replace")
        text = text if len(text) <= 120 else text[:117] + "..."
        return EpisodesFileError(f"{path}, line {lineno}: {why}: {text!r}. The other lines are left as they "
                                 "are; fix or delete this one (or pass --fresh to move the file aside and start "
                                 "again)")

    try:
        r = json.loads(line)
    except ValueError as e:  # JSONDecodeError and UnicodeDecodeError
        raise bad(f"not JSON ({e})") from None
    if not isinstance(r, dict):
        raise bad(f"not a JSON object but a {type(r).__name__}")
    missing = [f for f in REQUIRED_FIELDS if f not in r]
    if missing:
        raise bad(f"record missing the field(s) {', '.join(missing)}")
    for f, types in _FIELD_TYPES.items():
        v = r[f]
        if not isinstance(v, types) or (isinstance(v, bool) and bool not in types):
            raise bad(f"field {f!r} is {v!r}, expected {' or '.join(_JSON_NAME[t] for t in types)}")
    n = r.get(BATCH_FIELD, 1)
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise bad(f"field {BATCH_FIELD!r} is {n!r}, expected a positive integer")
    if BATCH_SEEDS_FIELD in r:
        seeds = r[BATCH_SEEDS_FIELD]
        if not isinstance(seeds, list) or not all(isinstance(x, int) and not isinstance(x, bool) for x in seeds) \
                or r["seed"] not in seeds or len(set(seeds)) != len(seeds):
            raise bad(f"field {BATCH_SEEDS_FIELD!r} is {seeds!r}, expected a list of distinct integer seeds with "
                      f"the record's own ({r['seed']})")
    return r


def _scan(path: Path) -> tuple[list[tuple[int, dict]], int | None, bytes]:
    """``([(line number, record)], torn, tail)``: every complete record (first of duplicates),
    and the byte offset at which an unterminated, unreadable last line ``tail`` starts (None
    if there is none). A terminated line that is not a record raises :class:`EpisodesFileError`."""
    if not path.exists():
        return [], None, b""
    raw = path.read_bytes()
    lines = raw.split(b"\n")
    tail = lines.pop()  # b"" when the file ends with a newline
    out, seen = [], set()

    def add(n: int, r: dict) -> None:
        if _key(r) not in seen:
            seen.add(_key(r))
            out.append((n, r))

    for n, line in enumerate(lines, 1):
        if line.strip():
            add(n, _parse(path, n, line))
    torn = None
    if tail.strip():
        try:
            add(len(lines) + 1, _parse(path, len(lines) + 1, tail))  # complete but for its newline: kept
        except EpisodesFileError:
            torn = len(raw) - len(tail)
    return out, torn, tail


def _repair(path: Path, torn: int | None, tail: bytes) -> None:
    """Cut an unreadable unterminated last line off, or end a complete one with its newline."""
    if torn is not None:
        with open(path, "r+b") as f:
            f.truncate(torn)
    elif tail.strip():
        with open(path, "ab") as f:
            f.write(b"\n")


def read_episodes(path: Path, repair: bool = False) -> list[dict]:
    """Complete records in ``path`` (first of duplicates).

    An unterminated last line that does not parse was torn by a killed writer: it is skipped
    with a :class:`TornLineWarning` (with ``repair``, cut off the file; its episode runs
    again). Any other line that is not a record is an :class:`EpisodesFileError` naming the
    line, raised before the file is touched.
    """
    path = Path(path)
    recs, torn, tail = _scan(path)
    if torn is not None:
        n = path.read_bytes()[:torn].count(b"\n") + 1
        warnings.warn(f"{path}, line {n}: dropped a torn last line ({len(tail)} bytes, no newline: a run "
                      f"killed mid-write){'; it was cut off and its episode will be run again' if repair else ''}",
                      TornLineWarning, stacklevel=2)
    if repair:
        _repair(path, torn, tail)
    return [r for _, r in recs]


def start_fresh(out_dir: str | Path) -> Path | None:
    """Move ``out_dir/episodes.jsonl`` aside (never deleted, never over another backup);
    returns where it went, or None if there was none."""
    path = Path(out_dir) / EPISODES_FILE
    if not path.exists():
        return None
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    for i in range(1000):
        backup = path.with_name(f"{path.name}.{stamp}{f'-{i}' if i else ''}.bak")
        if not backup.exists():
            os.rename(path, backup)
            return backup
    raise FileExistsError(f"too many backups of {path} from {stamp}")


def _current_versions(pairs: Iterable[tuple[str, str]]) -> dict[tuple[str, str], dict]:
    """The provenance this run stamps on each (task, embodiment): see :mod:`umiable_bench.provenance`."""
    from umiable_bench import provenance, registry

    out = {}
    for t, e in pairs:
        try:
            h = provenance.config_hash(registry.make_task(t), registry.make_embodiment(e))
        except ValueError:  # a record of a task or embodiment this code does not have
            h = None
        out[(t, e)] = provenance.stamp(h)
    return out


def check_versions(path: Path, records: list[tuple[int, dict]], current: dict[tuple[str, str], dict]) -> None:
    """Raise :class:`VersionMismatchError` if a record was made by another version than ``current``."""
    from umiable_bench import provenance

    groups: dict[tuple[str, str], list[tuple[int, dict]]] = {}
    for n, r in records:
        cur = current[(r["task"], r["embodiment"])]
        if not provenance.same_version(r, cur):
            groups.setdefault((provenance.describe(r), provenance.describe(cur)), []).append((n, r))
    if not groups:
        return
    n_bad = sum(len(g) for g in groups.values())
    lines = [f"{path} holds {n_bad} of {len(records)} episodes made by another version than this run:"]
    for (old, new), g in list(groups.items())[:5]:
        n, r = g[0]
        more = f" and {len(g) - 1} more" if len(g) > 1 else ""
        lines += [f"  line {n} ({r['agent']} {r['task']}-{r['embodiment']} seed {r['seed']}){more}: {old}",
                  f"    this run: {new}"]
    if len(groups) > 5:
        lines.append(f"  ... and {len(groups) - 5} more combinations")
    lines.append("Resuming would mix them: pass --fresh to move the file aside (it is kept) and start again, "
                 "or --allow-mixed to add to it anyway.")
    raise VersionMismatchError("\n".join(lines))


def preflight(jobs: Iterable[Job]) -> dict[tuple[str, str, str], dict[str, Any]]:
    """Make each (agent, params) of ``jobs`` once here and :meth:`~umiable_bench.agent.Agent.prepare`
    it for each of its tasks, so that what can fail before an episode (a parameter the agent
    does not take, a checkpoint that does not load or is another task's) fails now, once, as a
    :class:`PreflightError`, instead of as an error row per episode. Returns what each
    (agent, params, task) will run with (e.g. ``checkpoint_sha``)."""
    from umiable_bench.agent import make_agent

    out: dict[tuple[str, str, str], dict[str, Any]] = {}
    agents: dict[tuple[str, str], Any] = {}
    for j in jobs:
        key = (j.agent, j.params, j.task)
        if key in out:
            continue
        label = j.agent + (f" {j.params}" if j.params else "")
        try:
            if (j.agent, j.params) not in agents:
                agents[(j.agent, j.params)] = make_agent(j.agent, **j.agent_params)
            prepare = getattr(agents[(j.agent, j.params)], "prepare", None)
            out[key] = dict(prepare(j.task) or {}) if prepare is not None else {}
        except Exception as e:  # noqa: BLE001 - whatever the agent raises is the reason
            why = " ".join(str(e).split()) or type(e).__name__
            raise PreflightError(f"agent {label} cannot run {j.task}: {why}") from e
    return out


def check_weights(path: Path, records: list[tuple[int, dict]],
                  prepared: Mapping[tuple[str, str, str], Mapping[str, Any]]) -> None:
    """Raise :class:`VersionMismatchError` if a finished record of an (agent, params, task)
    was made with other weights (another ``checkpoint_sha``, or whatever else the agent's
    ``prepare`` names) than this run's: a checkpoint retrained into the same file."""
    bad: list[tuple[int, dict, str, Any, Any]] = []
    for n, r in records:
        ident = prepared.get((r["agent"], params_key(r.get("agent_params")), r["task"]), {})
        for field, value in ident.items():
            if r.get("success") is not None and r.get(field) != value:
                bad.append((n, r, field, r.get(field), value))
                break
    if not bad:
        return
    n, r, field, old, new = bad[0]
    more = f" and {len(bad) - 1} more" if len(bad) > 1 else ""
    raise VersionMismatchError(
        f"{path} holds {len(bad)} of {len(records)} episodes made with other weights than this run: line {n} "
        f"({r['agent']} {r['task']}-{r['embodiment']} seed {r['seed']}){more} has {field} {old!r}, this run "
        f"{new!r}. Resuming would mix them: pass --fresh to move the file aside (it is kept) and start again, "
        "or --allow-mixed to add to it anyway.")


_ENV_CACHE: dict = {}
_AGENT_CACHE: dict = {}


def _envs(task: str, embodiment: str, n: int) -> list:
    """``n`` envs of the pair, made once per worker and reused."""
    import gymnasium as gym

    import umiable_bench  # noqa: F401  (registers the ids)
    from umiable_bench import registry

    envs = _ENV_CACHE.setdefault((task, embodiment), [])
    while len(envs) < n:
        envs.append(gym.make(registry.env_id(task, embodiment)))
    return envs[:n]


def _agent(job: Job):
    from umiable_bench.agent import make_agent

    akey = (job.agent, job.params, job.task, job.embodiment)
    if akey not in _AGENT_CACHE:
        _AGENT_CACHE[akey] = make_agent(job.agent, **job.agent_params)
    return _AGENT_CACHE[akey]


def run_job(job: Job) -> dict:
    """Run one episode (in a worker process; envs and agents are cached per worker)."""
    from umiable_bench.agent import run_episode

    env = _envs(job.task, job.embodiment, 1)[0]
    t0 = time.perf_counter()
    r = run_episode(env, _agent(job), job.seed)
    return _record(job, r, time.perf_counter() - t0)


def _record(job: Job, result, wall_time: float, unit: Unit | None = None) -> dict:
    from umiable_bench.agent import episode_record

    return {**_job_fields(job), **episode_record(job.task, job.embodiment, job.seed, result),
            "wall_time": wall_time, **(unit.fields() if unit else {})}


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


def run_unit(unit: Unit) -> list[dict]:
    """The records of a unit's episodes (in a worker process). A batch runs in lockstep
    (:func:`umiable_bench.agent.run_episodes`); each of its records' ``wall_time`` is the
    batch's over its episodes, so wall times still add up to the worker's time."""
    if unit.batch_envs == 1:
        return [run_job(j) for j in unit.jobs]
    from umiable_bench.agent import run_episodes

    job0 = unit.jobs[0]
    envs = _envs(job0.task, job0.embodiment, len(unit.jobs))
    t0 = time.perf_counter()
    results = run_episodes(envs, _agent(job0), [j.seed for j in unit.jobs])
    share = (time.perf_counter() - t0) / len(unit.jobs)
    return [_record(j, r, share, unit) for j, r in zip(unit.jobs, results) if j.seed in unit.write]


def _job_fields(job: Job) -> dict[str, Any]:
    out: dict[str, Any] = {"agent": job.agent}
    if job.params:
        out["agent_params"] = job.agent_params
    return out


def error_record(job: Job, error: str, unit: Unit | None = None) -> dict[str, Any]:
    """The row of an episode that could not be run (twice): success null, the reason kept."""
    return {**_job_fields(job), "task": job.task, "embodiment": job.embodiment, "seed": job.seed,
            "success": None, "tracking_error_mean": None, "tracking_error_max": None, ERROR_FIELD: error,
            **(unit.fields() if unit else {})}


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


def check_batching(path: Path, records: list[tuple[int, dict]], batch_envs: int) -> None:
    """Raise :class:`VersionMismatchError` if a record was run with another batch size than
    this run gives its agent: batched episodes depend on their batch-mates, so a file holds
    one way of running each agent (records of agents this code does not know are left be)."""
    from umiable_bench import agent as agent_mod

    bad: dict[tuple[str, int, int], list[tuple[int, dict]]] = {}
    wants = {a: batch_envs if multi_env(a) else 1 for a in {r["agent"] for _, r in records} if a in agent_mod.AGENTS}
    for n, r in records:
        if r["agent"] not in wants:
            continue
        want = wants[r["agent"]]
        have = r.get(BATCH_FIELD, 1)
        if have != want:
            bad.setdefault((r["agent"], have, want), []).append((n, r))
    if not bad:
        return
    lines = [f"{path} holds episodes run with another batch size (--batch-envs) than this run:"]
    for (agent, have, want), g in bad.items():
        lines.append(f"  {len(g)} {agent} episode(s) with batch_envs {have} (first on line {g[0][0]}); "
                     f"this run: {want}")
    lines.append("A batched episode depends on its batch-mates: pass the same --batch-envs to resume, --fresh "
                 "to move the file aside (it is kept) and start again, or --allow-mixed to add to it anyway.")
    raise VersionMismatchError("\n".join(lines))


EXECUTORS = ("process", "ray")


def evaluate(jobs: list[Job], out_dir: str | Path, workers: int = 1, progress: bool = True,
             allow_mixed: bool = False, fresh: bool = False, executor: str = "process",
             batch_envs: int = 1) -> list[dict]:
    """Run every job not yet in ``out_dir/episodes.jsonl``; returns all records for ``jobs``.

    ``executor``: ``"process"`` (a local spawn pool of ``workers`` processes; one worker runs
    in this process) or ``"ray"`` (the same jobs as Ray tasks, ``workers`` at a time: on the
    cluster at ``RAY_ADDRESS`` if that is set, else on a local Ray with ``workers`` CPUs).
    Records are the same either way: an episode is a function of its seed.

    ``batch_envs`` > 1: each worker steps up to that many episodes of an agent that can hold
    several envs (``multi_env``: ``dp``, ``eadp``) in lockstep, one batched policy call per
    step (:func:`plan_units`); other agents run one episode at a time. A batched episode is a
    function of its seed and its batch's seeds, which its record carries (``batch_envs``,
    ``batch_seeds``), so it is the same with any number of workers or executor, and a file
    holds one batch size per agent (:func:`check_batching`, with ``allow_mixed`` as for
    versions). Batches are written whole when they finish.

    ``fresh`` first moves an existing file aside (:func:`start_fresh`); ``allow_mixed`` resumes
    over records of another version instead of raising :class:`VersionMismatchError`.
    """
    from tqdm import tqdm

    if executor not in EXECUTORS:
        raise ValueError(f"executor {executor!r} is not one of {EXECUTORS}")
    _check_positive("workers", workers)
    _check_positive("batch_envs", batch_envs)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / EPISODES_FILE
    if fresh:
        start_fresh(out)
    existing, torn, tail = _scan(path)
    done = {_key(r) for _, r in existing}
    todo = [j for j in sorted(set(jobs)) if j.key not in done]
    pairs = {(j.task, j.embodiment) for j in jobs} | {(r["task"], r["embodiment"]) for _, r in existing}
    current = _current_versions(sorted(pairs))
    if todo:  # what can fail before an episode fails now, once (and says which weights this run uses)
        prepared = preflight(todo)
    if todo and not allow_mixed:  # with nothing to run nothing is mixed in: a re-report reads them as they are
        check_versions(path, existing, current)
        check_weights(path, existing, prepared)
        check_batching(path, existing, batch_envs)
    read_episodes(path, repair=True)  # the file is good: cut a torn last line (with a warning)
    planned = {j.key for j in jobs}
    already = sum(_key(r) in planned for _, r in existing)
    if progress and already:
        print(f"resuming {path}: {already} of {len(planned)} episodes already done, {len(todo)} to run",
              file=sys.stderr)
    if todo:
        units = plan_units(jobs, batch_envs, [r for _, r in existing])  # each todo job written by one unit
        bar = tqdm(total=len(todo), desc="episodes", disable=not progress, unit="ep")
        wins = runs = errors = 0
        with open(path, "a", encoding="utf-8") as f, _StopOnSignal(), _closing(bar):
            for rec in (_run_ray(units, workers) if executor == "ray" else _run(units, workers)):
                if rec.get("success") is None:
                    errors += 1
                else:
                    wins, runs = wins + bool(rec["success"]), runs + 1
                bar.set_postfix_str(f"success {wins}/{runs}" + (f", {errors} errors" if errors else ""),
                                    refresh=False)
                rec = {**rec, **current[(rec["task"], rec["embodiment"])]}
                f.write(json.dumps(rec, sort_keys=True) + "\n")
                f.flush()
                os.fsync(f.fileno())
                bar.update(1)
    return [r for r in read_episodes(path) if _key(r) in planned]


class _StopOnSignal(SignalHandlers):
    """SIGINT and SIGTERM end the run as Ctrl-C does: an :class:`~umiable_bench.signals.Interrupted`
    (a ``KeyboardInterrupt``) raised between writes, so every finished episode is on disk."""

    def handle(self, signum: int) -> None:
        raise Interrupted(signum, "")


class _closing:
    """Close a progress bar however the block ends, so that a message printed after an
    interrupt starts on a clean line instead of inside the bar (which would redraw over it)."""

    def __init__(self, bar) -> None:
        self.bar = bar

    def __enter__(self):
        return self.bar

    def __exit__(self, *exc) -> None:
        self.bar.close()


def _registered(units: list[Unit]) -> dict:
    """What the units' jobs need of this process's registries (the user's own agents, tasks and
    embodiments too), for the spawned workers, which start from the built-ins only."""
    import pickle

    from umiable_bench import agent as agent_mod
    from umiable_bench import registry

    jobs = [j for u in units for j in u.jobs]
    need = {"agents": {j.agent for j in jobs}, "tasks": {j.task for j in jobs},
            "embodiments": {j.embodiment for j in jobs}}
    tables = {"agents": agent_mod.AGENTS, "tasks": registry.TASKS, "embodiments": registry.EMBODIMENTS}
    out: dict = {k: {} for k in tables}
    for kind, names in need.items():
        for n in sorted(names):
            f = tables[kind][n]
            try:
                pickle.dumps(f)
            except Exception:
                raise ValueError(f"the {kind[:-1]} {n!r} is registered with {f!r}, which cannot be sent to worker "
                                 "processes: register it as a 'module:attr' string or a module-level class, "
                                 "or run with one worker") from None
            out[kind][n] = f
    out["time_limits"] = {t: registry.TIME_LIMITS[t] for t in need["tasks"]}
    return out


def single_thread() -> None:
    """One torch (and OpenMP) thread per evaluating process. Two workers with two threads each
    on two cores made DP episodes 5-10x slower (OpenMP threads spin waiting on each other), and
    a fixed thread count keeps an episode's floating-point sums, so its outcome, the same in
    every process."""
    os.environ["OMP_NUM_THREADS"] = "1"
    import torch

    if torch.get_num_threads() != 1:
        torch.set_num_threads(1)


def _init_worker(registered: dict) -> None:
    from umiable_bench import agent as agent_mod
    from umiable_bench import registry

    single_thread()
    for n, f in registered["tasks"].items():
        if registry.TASKS.get(n) != f:
            registry.register_task(n, f, time_limit=registered["time_limits"][n])
    for n, f in registered["embodiments"].items():
        if registry.EMBODIMENTS.get(n) != f:
            registry.register_embodiment(n, f)
    for n, f in registered["agents"].items():
        if agent_mod.AGENTS.get(n) != f:
            agent_mod.register_agent(n, f)


def _describe(e: BaseException) -> str:
    text = f"{type(e).__name__}: {e}"
    return text if len(text) <= 500 else text[:497] + "..."


_DIED = "its worker process died (killed or crashed) twice"


class _Schedule:
    """Which unit starts next, and what a failure costs; one rule for every executor.

    The units start in order, at most ``workers`` at a time. A unit that failed (it raised, or
    the worker that ran it died) waits until nothing else is in flight and then runs alone, so
    that a second death is its own; after ``1 + RETRIES`` failures an episode becomes an error
    row, and a batch is split into its episodes, each a unit of its own (with its own
    attempts), so that one bad episode does not cost its batch-mates theirs. The caller asks
    :meth:`next` for a unit, submits it, and only then calls :meth:`started` (a submission
    refused by a broken pool leaves the unit where it was)."""

    def __init__(self, units: list[Unit], workers: int) -> None:
        self.workers = workers
        self.queue = list(units)[::-1]  # pop() from the end: the units in order
        self.retries: list[Unit] = []  # each runs alone
        self.failures: dict[Unit, int] = {}
        self.alone = False  # a retry is in flight: nothing may start beside it
        self._from: list[Unit] | None = None

    def pending(self) -> bool:
        return bool(self.queue or self.retries)

    def next(self, running: int) -> Unit | None:
        if not running:
            self.alone = False
        self._from = None
        if self.retries:
            self._from = None if running else self.retries
        elif not self.alone and self.queue and running < self.workers:
            self._from = self.queue
        return self._from[-1] if self._from else None

    def started(self) -> None:
        self.alone = self._from is self.retries
        self._from.pop()
        self._from = None

    def failed(self, unit: Unit, why: str) -> list[dict]:
        """Charge ``unit`` an attempt: the error rows of a single episode that has none left
        (a spent batch is split and queued next, episode by episode), else none (it reruns)."""
        self.failures[unit] = self.failures.get(unit, 0) + 1
        if self.failures[unit] <= RETRIES:
            self.retries.append(unit)
            return []
        if len(unit.jobs) > 1:  # its members on disk already are not run again
            self.queue += [Unit((j,), unit.batch_envs) for j in reversed(unit.jobs) if j.seed in unit.write]
            return []
        return [error_record(unit.jobs[0], why, unit)]


def _run(units: list[Unit], workers: int) -> Iterator[dict]:
    """Records of the units' episodes as they finish (error rows for those that failed)."""
    if workers > 1:
        yield from _run_pool(units, workers)
        return
    single_thread()  # as the workers do: the same floating-point sums as in a pool
    sched = _Schedule(units, 1)
    while sched.pending():
        unit = sched.next(0)
        sched.started()
        try:
            recs = run_unit(unit)
        except Exception as e:  # noqa: BLE001  one bad episode must not end the run
            recs = sched.failed(unit, _describe(e))
        yield from recs


def _ray_job(registered: dict, unit: Unit) -> list[dict]:
    """A Ray task: the worker gets the parent's registrations, then runs the unit."""
    _init_worker(registered)  # and one thread
    return run_unit(unit)


def _run_ray(units: list[Unit], workers: int) -> Iterator[dict]:
    """The units as Ray tasks, with :class:`_Schedule`'s rule (at most ``workers`` in flight; a
    task that raises or whose worker dies runs once more, alone, then is an error row)."""
    try:
        import ray
    except ImportError:
        raise RuntimeError("--executor ray needs Ray: pip install 'umiable-bench[ray]'") from None
    import sys

    started = not ray.is_initialized()
    if started:
        address = os.environ.get("RAY_ADDRESS")
        # workers inherit this process's import path (a user's agent module, the source tree)
        env = {"env_vars": {"PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}}
        kw = {"address": address} if address else {"num_cpus": workers, "include_dashboard": False}
        ray.init(runtime_env=env, log_to_driver=False, configure_logging=False, **kw)
    task = ray.remote(num_cpus=1, max_retries=0)(_ray_job)
    registered = ray.put(_registered(units))
    sched = _Schedule(units, workers)
    running: dict = {}
    try:
        while sched.pending() or running:
            while (unit := sched.next(len(running))) is not None:
                running[task.remote(registered, unit)] = unit
                sched.started()
            done, _ = ray.wait(list(running), num_returns=1)
            for ref in done:
                unit = running.pop(ref)
                try:
                    recs = ray.get(ref)
                except Exception as e:  # noqa: BLE001  RayTaskError, WorkerCrashedError, ...
                    recs = sched.failed(unit, _describe(e))
                yield from recs
    finally:
        for ref in running:
            ray.cancel(ref, force=True)
        if started:
            ray.shutdown()


def _run_pool(units: list[Unit], workers: int) -> Iterator[dict]:
    """A spawn process pool with :class:`_Schedule`'s rule. At most ``workers`` units are in
    flight, so when a worker dies the units it may have been running are known: the pool
    breaks, and each of them is charged an attempt."""
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    ctx = mp.get_context("spawn")
    registered = _registered(units)

    def pool() -> ProcessPoolExecutor:
        return ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker, initargs=(registered,))

    sched = _Schedule(units, workers)
    ex = pool()
    running: dict = {}
    try:
        while sched.pending() or running:
            broken = False
            try:
                while (unit := sched.next(len(running))) is not None:
                    running[ex.submit(run_unit, unit)] = unit
                    sched.started()
            except BrokenProcessPool:  # it broke since the last wait: that unit never started
                broken = True
            if running and not broken:
                done, _ = wait(running, return_when=FIRST_COMPLETED)
                for fut in done:
                    unit = running.pop(fut)
                    try:
                        recs = fut.result()
                    except BrokenProcessPool:
                        broken = True
                        recs = sched.failed(unit, _DIED)
                    except Exception as e:  # noqa: BLE001
                        recs = sched.failed(unit, _describe(e))
                    yield from recs
            if broken:
                for unit in running.values():  # the pool is gone: all in flight are charged
                    yield from sched.failed(unit, _DIED)
                running.clear()
                ex.shutdown(wait=False, cancel_futures=True)
                ex = pool()
    except BaseException:  # an interrupt (SIGINT, SIGTERM): the episodes in flight are lost anyway,
        _stop_workers(ex)  # so end them now instead of waiting for them to finish
        raise
    finally:
        ex.shutdown(wait=True, cancel_futures=True)


def _stop_workers(ex) -> None:
    for proc in list((getattr(ex, "_processes", None) or {}).values()):
        try:
            proc.terminate()
        except (OSError, ValueError, AttributeError):  # already gone
            pass
