"""Parallel, resumable evaluation: every (agent, task, embodiment, seed) episode once.

Each finished episode is appended to ``episodes.jsonl`` as one line and fsync'ed, by the
parent process only. A run that is killed loses at most the episodes in flight (they were
never written) and a restart skips every episode already on disk, so nothing is lost or
repeated; a torn last line from a kill mid-write is cut off on resume.

Agents: ``replay`` (open-loop replay of the scripted demonstrations). The learned baselines
plug in here as further agents.
"""
from __future__ import annotations

import json
import multiprocessing as mp
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

AGENTS = ("replay",)
EPISODES_FILE = "episodes.jsonl"


@dataclass(frozen=True, order=True)
class Job:
    agent: str
    task: str
    embodiment: str
    seed: int

    @property
    def key(self) -> tuple:
        return (self.agent, self.task, self.embodiment, self.seed)


def plan_jobs(agents: Iterable[str], tasks: Iterable[str], embodiments: Iterable[str],
              episodes: int, seed: int = 0) -> list[Job]:
    from umiable_bench import registry

    if not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be a positive int, got {episodes!r}")
    agents, tasks, embodiments = list(agents), list(tasks), list(embodiments)
    for a in agents:
        if a not in AGENTS:
            raise ValueError(f"unknown agent {a!r}; known agents: {list(AGENTS)}")
    for t in tasks:
        registry.make_task(t)
    for e in embodiments:
        registry.make_embodiment(e)
    return [Job(a, t, e, s) for a in agents for t in tasks for e in embodiments
            for s in range(seed, seed + episodes)]


def read_episodes(path: Path, repair: bool = False) -> list[dict]:
    """Complete records in ``path``; with ``repair`` a torn trailing line is truncated away."""
    if not path.exists():
        return []
    raw = path.read_bytes()
    good_end = raw.rfind(b"\n") + 1
    records, seen = [], set()
    for line in raw[:good_end].splitlines():
        if not line.strip():
            continue
        r = json.loads(line)
        k = (r["agent"], r["task"], r["embodiment"], r["seed"])
        if k not in seen:
            seen.add(k)
            records.append(r)
    if repair and good_end < len(raw):
        with open(path, "r+b") as f:
            f.truncate(good_end)
    return records


_ENV_CACHE: dict = {}


def run_job(job: Job) -> dict:
    """Run one episode (in a worker process; envs are cached per worker)."""
    import gymnasium as gym

    import umiable_bench  # noqa: F401  (registers the ids)
    from umiable_bench import registry
    from umiable_bench.replay import replay_episode

    key = (job.task, job.embodiment)
    if key not in _ENV_CACHE:
        _ENV_CACHE[key] = gym.make(registry.env_id(job.task, job.embodiment))
    env = _ENV_CACHE[key]
    if job.agent == "replay":
        rec = replay_episode(job.task, job.embodiment, job.seed, env)
    else:  # pragma: no cover - plan_jobs rejects unknown agents
        raise ValueError(f"unknown agent {job.agent!r}")
    return {"agent": job.agent, **rec}


def evaluate(jobs: list[Job], out_dir: str | Path, workers: int = 1, progress: bool = True) -> list[dict]:
    """Run every job not yet in ``out_dir/episodes.jsonl``; returns all records for ``jobs``."""
    from tqdm import tqdm

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / EPISODES_FILE
    done = {(r["agent"], r["task"], r["embodiment"], r["seed"]) for r in read_episodes(path, repair=True)}
    todo = [j for j in sorted(set(jobs)) if j.key not in done]
    if todo:
        bar = tqdm(total=len(todo), desc="episodes", disable=not progress, unit="ep")
        with open(path, "a", encoding="utf-8") as f:
            for rec in _run(todo, workers):
                f.write(json.dumps(rec, sort_keys=True) + "\n")
                f.flush()
                os.fsync(f.fileno())
                bar.update(1)
        bar.close()
    wanted = {j.key for j in jobs}
    return [r for r in read_episodes(path) if (r["agent"], r["task"], r["embodiment"], r["seed"]) in wanted]


def _run(jobs: list[Job], workers: int) -> Iterator[dict]:
    if workers <= 1:
        for j in jobs:
            yield run_job(j)
        return
    ctx = mp.get_context("spawn")
    # chunks keep one worker on one task x embodiment for a while, so its env cache pays off
    with ctx.Pool(workers) as pool:
        yield from pool.imap_unordered(run_job, jobs, chunksize=max(1, min(8, len(jobs) // (4 * workers))))
