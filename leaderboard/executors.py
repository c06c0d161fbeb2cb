"""Where units run: in this process, a spawn process pool, or Ray; and what a worker does
with a unit (its envs and agents cached per worker, one thread each)."""
from __future__ import annotations

import multiprocessing as mp
import os
import time
from typing import Iterator

from umiable_bench.leaderboard.plan import Job, Unit
from umiable_bench.leaderboard.records import _job_fields
from umiable_bench.leaderboard.schedule import _DIED, _describe, _Schedule

_ENV_CACHE: dict = {}


_AGENT_CACHE: dict = {}
_LAST_RUN: list = [None]  # the run whose agents _AGENT_CACHE holds (_init_worker)


def _envs(task: str, embodiment: str, n: int, env_kwargs: dict | None = None) -> list:
    """``n`` envs of the pair with those keyword arguments, made once per worker and reused."""
    import gymnasium as gym

    import umiable_bench  # noqa: F401  (registers the ids)
    from umiable_bench import registry

    kwargs = env_kwargs or {}
    envs = _ENV_CACHE.setdefault((task, embodiment, tuple(sorted(kwargs.items()))), [])
    while len(envs) < n:
        envs.append(gym.make(registry.env_id(task, embodiment), **kwargs))
    return envs[:n]


def _agent(job: Job):
    from umiable_bench.agent import make_agent

    akey = (job.agent, job.params, job.task, job.embodiment)
    if akey not in _AGENT_CACHE:
        agent = make_agent(job.agent, **job.agent_params)
        prepare = getattr(agent, "prepare", None)
        if prepare is not None:  # as preflight did in the evaluating process: this is the agent that plays
            prepare(job.task)
        _AGENT_CACHE[akey] = agent
    return _AGENT_CACHE[akey]


def run_job(job: Job) -> dict:
    """Run one episode (in a worker process; envs and agents are cached per worker)."""
    from umiable_bench.agent import run_episode

    env = _envs(job.task, job.embodiment, 1, job.env_kwargs)[0]
    t0 = time.perf_counter()
    r = run_episode(env, _agent(job), job.seed)
    return _record(job, r, time.perf_counter() - t0)


def _record(job: Job, result, wall_time: float, unit: Unit | None = None) -> dict:
    from umiable_bench.agent import episode_record

    return {**_job_fields(job), **episode_record(job.task, job.embodiment, job.seed, result),
            "wall_time": wall_time, **(unit.fields() if unit else {})}


def run_unit(unit: Unit) -> list[dict]:
    """The records of a unit's episodes (in a worker process). A batch runs in lockstep
    (:func:`umiable_bench.agent.run_episodes`); each of its records' ``wall_time`` is the
    batch's over its episodes, so wall times still add up to the worker's time."""
    if unit.batch_envs == 1:
        return [run_job(j) for j in unit.jobs]
    from umiable_bench.agent import run_episodes

    job0 = unit.jobs[0]
    envs = _envs(job0.task, job0.embodiment, len(unit.jobs), job0.env_kwargs)
    t0 = time.perf_counter()
    results = run_episodes(envs, _agent(job0), [j.seed for j in unit.jobs])
    share = (time.perf_counter() - t0) / len(unit.jobs)
    return [_record(j, r, share, unit) for j, r in zip(unit.jobs, results) if j.seed in unit.write]


EXECUTORS = ("process", "ray")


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
    out["run"] = os.urandom(8).hex()  # a long-lived (Ray) worker makes its agents anew for each run
    return out


def single_thread() -> None:
    """One torch (and OpenMP) thread per evaluating process. Two workers with two threads each
    on two cores made DP episodes 5-10x slower (OpenMP threads spin waiting on each other), and
    a fixed thread count keeps an episode's floating-point sums, so its outcome, the same in
    every process."""
    os.environ["OMP_NUM_THREADS"] = "1"
    import torch

    from umiable_bench.embodiments.box_qp import single_thread_blas

    single_thread_blas()  # numpy was imported before this ran: its OpenBLAS needs its setter

    if torch.get_num_threads() != 1:
        torch.set_num_threads(1)


def _init_worker(registered: dict) -> None:
    from umiable_bench import agent as agent_mod
    from umiable_bench import registry

    single_thread()
    if registered.get("run") != _LAST_RUN[0]:
        _AGENT_CACHE.clear()
        _LAST_RUN[0] = registered.get("run")
    for n, f in registered["tasks"].items():
        if registry.TASKS.get(n) != f:
            registry.register_task(n, f, time_limit=registered["time_limits"][n])
    for n, f in registered["embodiments"].items():
        if registry.EMBODIMENTS.get(n) != f:
            registry.register_embodiment(n, f)
    for n, f in registered["agents"].items():
        if agent_mod.AGENTS.get(n) != f:
            agent_mod.register_agent(n, f)


def _run(units: list[Unit], workers: int) -> Iterator[dict]:
    """Records of the units' episodes as they finish (error rows for those that failed)."""
    if workers > 1:
        yield from _run_pool(units, workers)
        return
    single_thread()  # as the workers do: the same floating-point sums as in a pool
    # a fresh pool's workers start with no agent; so does this process, whose agents from an
    # earlier run may hold weights since rewritten in the same file
    _AGENT_CACHE.clear()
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

