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

Before the first episode every (agent, params) is made once here and prepared for its tasks
(:func:`preflight`): a parameter it does not take or a checkpoint that does not load is one
:class:`PreflightError`, not an error row per episode; and a file whose records were made
with other weights than this run's (``checkpoint_sha``) is refused as another version is.
SIGINT and SIGTERM end a run between writes (:class:`~umiable_bench.signals.Interrupted`).

The parts: :mod:`.plan` (jobs and units), :mod:`.records` (the file and its checks),
:mod:`.schedule` (retries), :mod:`.executors` (in process, a process pool, Ray); this module
runs them and re-exports their public names.
"""
from __future__ import annotations

import contextlib
import json
import os
import sys
from pathlib import Path
from typing import Any, Iterable

from umiable_bench.leaderboard.executors import EXECUTORS, _run, _run_ray, run_job, run_unit, single_thread
from umiable_bench.leaderboard.plan import (BATCH_FIELD, BATCH_SEEDS_FIELD, Job, Unit, _check_positive, _key,
                                            multi_env, params_key, plan_jobs, plan_units)
from umiable_bench.leaderboard.records import (ERROR_FIELD, EPISODES_FILE, REQUIRED_FIELDS, EpisodesFileError,
                                               TornLineWarning, VersionMismatchError, _current_versions, _scan,
                                               check_anchor, check_batching, check_versions, check_weights, error_record,
                                               read_episodes, start_fresh)
from umiable_bench.leaderboard.schedule import RETRIES, _Schedule  # noqa: F401  (the tests reach it here)
from umiable_bench.signals import Interrupted, SignalHandlers

__all__ = ["BATCH_FIELD", "BATCH_SEEDS_FIELD", "ERROR_FIELD", "EPISODES_FILE", "EXECUTORS", "REQUIRED_FIELDS",
           "RETRIES", "EpisodesFileError", "Job", "PreflightError", "TornLineWarning", "Unit", "VersionMismatchError",
           "check_batching", "check_versions", "check_weights", "error_record", "evaluate", "multi_env", "params_key",
           "plan_jobs", "plan_units", "preflight", "read_episodes", "run_job", "run_unit", "single_thread",
           "start_fresh"]


class PreflightError(ValueError):
    """An agent that cannot run a task, found before the first episode (it cannot be made
    with its parameters, or its checkpoint does not load); one line naming the agent, the
    task and why."""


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
    anchors = {j.anchor for j in jobs}
    if len(anchors) > 1:
        raise ValueError(f"one anchor per run, got {sorted(anchors)}")
    anchor = jobs[0].anchor_config if jobs else {"kind": "measured"}
    current = _current_versions(sorted(pairs), anchor)
    # what can fail before an episode fails now, once, and says which weights this run uses, for
    # every planned job (a group already done must not mix with one run now with other weights);
    # on a remote Ray cluster (RAY_ADDRESS) the agents are made there, so that may have what this
    # machine lacks (a module, a GPU): there the workers find out
    remote = executor == "ray" and bool(os.environ.get("RAY_ADDRESS"))
    with _StopOnSignal():
        prepared = preflight(jobs) if todo and not remote else {}
    if todo and not allow_mixed:  # with nothing to run nothing is mixed in: a re-report reads them as they are
        check_anchor(path, existing, anchor)
        check_versions(path, existing, current)
        check_weights(path, existing, prepared)
        check_batching(path, existing, batch_envs)
    read_episodes(path, repair=True)  # the file is good: cut a torn last line (with a warning)
    planned = {j.key for j in jobs}
    already = sum(_key(r) in planned for _, r in existing)
    if progress and already:
        print(f"resuming {path}: {already} of {len(planned)} episode{'s' * (len(planned) != 1)} already done, "
              f"{len(todo)} to run",
              file=sys.stderr)
    if todo:
        units = plan_units(jobs, batch_envs, [r for _, r in existing])  # each todo job written by one unit
        bar = tqdm(total=len(todo), desc="episodes", disable=not progress, unit="ep")
        wins = runs = errors = 0
        # the bar is closed however the block ends, so a line printed after an interrupt starts clean
        with open(path, "a", encoding="utf-8") as f, _StopOnSignal(), contextlib.closing(bar):
            for rec in (_run_ray(units, workers) if executor == "ray" else _run(units, workers)):
                if rec.get("success") is None:
                    errors += 1
                else:
                    wins, runs = wins + bool(rec["success"]), runs + 1
                failed = f", {errors} error{'s' * (errors != 1)}" if errors else ""
                bar.set_postfix_str(f"success {wins}/{runs}{failed}", refresh=False)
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
