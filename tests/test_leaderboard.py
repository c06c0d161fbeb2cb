"""The leaderboard's runner: resumable (nothing lost or repeated after a kill), deterministic, its
schedule, retries and provenance; the report on synthetic records is in test_report.py."""
import json
import os
import signal
import subprocess
import sys
import time

import pytest

from conftest import hold_action
from umiable_bench import agent as agent_mod
from umiable_bench.agent import Agent, register_agent
from umiable_bench.leaderboard.evaluate import EPISODES_FILE, TornLineWarning, evaluate, plan_jobs, read_episodes
from umiable_bench.leaderboard.report import write_report


def _keys(records):
    return [(r["agent"], r["task"], r["embodiment"], r["seed"]) for r in records]


def _outcome(r):
    """A record without the fields that time the machine (all else is the seed's)."""
    from umiable_bench.agent import TIMING_FIELDS

    return {k: v for k, v in r.items() if k not in TIMING_FIELDS}


def test_resume_after_torn_write_loses_and_repeats_nothing(tmp_path):
    jobs = plan_jobs(["replay"], ["PegInHole"], ["Oracle"], episodes=4)
    full = evaluate(jobs, tmp_path / "full", progress=False)
    part = tmp_path / "part"
    evaluate(jobs[:2], part, progress=False)
    with open(part / EPISODES_FILE, "a") as f:
        f.write('{"agent": "replay", "task": "PegIn')  # killed mid-write
    with pytest.warns(TornLineWarning, match="torn last line"):
        resumed = evaluate(jobs, part, progress=False)
    assert sorted(_keys(resumed)) == sorted(_keys(full))
    assert len(set(_keys(resumed))) == 4
    by_key = {k: r for k, r in zip(_keys(full), full)}
    for k, r in zip(_keys(resumed), resumed):
        assert _outcome(r) == _outcome(by_key[k])  # same seed, same episode
    lines = (part / EPISODES_FILE).read_text().splitlines()
    assert len(lines) == 4 and all(json.loads(x) for x in lines)


def test_killed_leaderboard_resumes(tmp_path):
    out = tmp_path / "lb"
    cmd = [sys.executable, "-m", "umiable_bench.cli", "evaluate", "--agent", "replay", "--episodes", "6",
           "--workers", "1", "--task", "PegInHole,RotateValve", "--embodiment", "Oracle", "--out", str(out)]
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    path = out / EPISODES_FILE
    deadline = time.time() + 120
    while time.time() < deadline and (not path.exists() or len(path.read_bytes().splitlines()) < 3):
        time.sleep(0.05)
    os.killpg(p.pid, signal.SIGKILL)
    p.wait()
    n_before = len(read_episodes(path))
    assert 3 <= n_before < 12
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    recs = read_episodes(path)
    assert len(recs) == 12 and len(set(_keys(recs))) == 12
    assert len(path.read_text().splitlines()) == 12
    assert "UMI-ability" in r.stdout
    for f in ("leaderboard.csv", "LEADERBOARD.md", "success_rates.png"):
        assert (out / f).stat().st_size > 0


def test_parallel_equals_serial(tmp_path):
    jobs = plan_jobs(["replay"], ["PegInHole"], ["Oracle"], episodes=4)
    a = evaluate(jobs, tmp_path / "a", workers=1, progress=False)
    b = evaluate(jobs, tmp_path / "b", workers=2, progress=False)
    key = lambda r: r["seed"]  # noqa: E731
    assert [_outcome(r) for r in sorted(a, key=key)] == [_outcome(r) for r in sorted(b, key=key)]


def test_report_and_bad_input(tmp_path):
    jobs = plan_jobs(["replay"], ["PegInHole"], ["Oracle"], episodes=2)
    recs = evaluate(jobs, tmp_path, progress=False)
    summary, md, _ = write_report(recs, tmp_path)
    assert summary.iloc[0].success_rate == pytest.approx(sum(r["success"] for r in recs) / 2)
    assert "| PegInHole |" in md
    with pytest.raises(ValueError, match="unknown agent 'DPX'"):
        plan_jobs(["DPX"], ["PegInHole"], ["Oracle"], 1)
    with pytest.raises(ValueError, match="episodes must be a positive int, got 0"):
        plan_jobs(["replay"], ["PegInHole"], ["Oracle"], 0)


# ---------------------------------------------------------------- provenance and a damaged file
def _write(path, records, tail=""):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(json.dumps(r, sort_keys=True) + "\n" for r in records) + tail)


def _fake(seed, **over):
    """A record as this code writes it, without running the episode."""
    from umiable_bench import provenance, registry

    h = provenance.config_hash(registry.make_task("PegInHole"), registry.make_embodiment("Oracle"))
    rec = {"agent": "replay", "task": "PegInHole", "embodiment": "Oracle", "seed": seed, "success": True,
           "strategy": "x", "sim_time": 1.0, "tracking_error_mean": 0.0, "tracking_error_max": 0.0,
           "failure": "", **provenance.stamp(h)}
    return {**rec, **over}


def test_records_carry_the_version(tmp_path):
    from umiable_bench import provenance, registry

    recs = evaluate(plan_jobs(["replay"], ["PegInHole"], ["Oracle"], episodes=2), tmp_path, progress=False)
    h = provenance.config_hash(registry.make_task("PegInHole"), registry.make_embodiment("Oracle"))
    for r in recs:
        assert {k: r[k] for k in provenance.FIELDS} == provenance.stamp(h)
    assert read_episodes(tmp_path / EPISODES_FILE) == recs


@pytest.mark.parametrize("over, old", [({"package_version": "0.0.9"}, "umiable-bench 0.0.9"),
                                       ({"git_commit": "f" * 40}, "commit ffffffffffff"),
                                       ({"config_hash": "0123456789ab"}, "config 0123456789ab")])
def test_results_of_another_version_are_refused_then_mixed_or_moved_aside(tmp_path, over, old):
    from umiable_bench import provenance
    from umiable_bench.leaderboard.evaluate import VersionMismatchError

    path = tmp_path / EPISODES_FILE
    _write(path, [_fake(0), _fake(1, **over)])
    before = path.read_bytes()
    jobs = plan_jobs(["replay"], ["PegInHole"], ["Oracle"], episodes=2)
    more = plan_jobs(["replay"], ["PegInHole"], ["Oracle"], episodes=3)  # seed 2 would be added
    with pytest.raises(VersionMismatchError) as e:
        evaluate(more, tmp_path, progress=False)
    msg = str(e.value)
    assert str(path) in msg and "1 of 2 episodes" in msg and "line 2" in msg and old in msg
    assert f"this run: {provenance.describe(_fake(0))}" in msg and "--fresh" in msg and "--allow-mixed" in msg
    assert path.read_bytes() == before  # untouched
    # nothing to run (both seeds are on disk): nothing is mixed in, the records are read as they are
    assert evaluate(jobs, tmp_path, progress=False) == [_fake(0), _fake(1, **over)]
    assert path.read_bytes() == before
    # fresh: the old file is moved aside intact and the episodes are run again
    fresh = evaluate(jobs, tmp_path, progress=False, fresh=True)
    backups = list(tmp_path.glob(EPISODES_FILE + ".*.bak"))
    assert len(backups) == 1 and backups[0].read_bytes() == before
    assert len(fresh) == 2 and all(provenance.same_version(r, _fake(0)) for r in fresh)
    evaluate(jobs, tmp_path, progress=False, fresh=True)  # a second backup never replaces the first
    assert len(list(tmp_path.glob(EPISODES_FILE + ".*.bak"))) == 2


def test_records_without_a_version_are_another_version(tmp_path):
    from umiable_bench import provenance
    from umiable_bench.leaderboard.evaluate import VersionMismatchError

    old = {k: v for k, v in _fake(0).items() if k not in provenance.FIELDS}
    _write(tmp_path / EPISODES_FILE, [old])
    with pytest.raises(VersionMismatchError, match="no version recorded"):
        evaluate(plan_jobs(["replay"], ["PegInHole"], ["Oracle"], episodes=2), tmp_path, progress=False)


@pytest.mark.parametrize("line, why", [("not json at all", "not JSON"), ("[1, 2]", "not a JSON object"),
                                       ('{"agent": "replay", "task": "PegInHole"}',
                                        "record missing the field(s) embodiment, seed, success"),
                                       (None, "field 'seed' is '1', expected an integer"),
                                       (json.dumps({**_fake(1), "batch_seeds": [0, 2], "batch_envs": 2}),
                                        "field 'batch_seeds' is [0, 2], expected a list of distinct integer "
                                        "seeds with the record's own (1)"),
                                       (json.dumps({**_fake(1), "batch_envs": 0}),
                                        "field 'batch_envs' is 0, expected a positive integer")])
def test_a_bad_line_is_a_clear_error_and_loses_nothing(tmp_path, line, why):
    from umiable_bench.leaderboard.evaluate import EpisodesFileError

    path = tmp_path / EPISODES_FILE
    line = json.dumps(_fake("1")) if line is None else line
    path.write_text(json.dumps(_fake(0)) + "\n" + line + "\n" + json.dumps(_fake(2)) + "\n")
    before = path.read_bytes()
    for call in (lambda: read_episodes(path, repair=True),
                 lambda: evaluate(plan_jobs(["replay"], ["PegInHole"], ["Oracle"], 3), tmp_path, progress=False)):
        with pytest.raises(EpisodesFileError) as e:
            call()
        assert f"{path}, line 2: {why}" in str(e.value)
        assert path.read_bytes() == before


def test_torn_last_line_is_dropped_with_a_warning_and_a_complete_one_kept(tmp_path):
    path = tmp_path / EPISODES_FILE
    _write(path, [_fake(0)], tail='{"agent": "replay", "task": "PegIn')
    with pytest.warns(TornLineWarning, match=r"line 2: dropped a torn last line"):
        assert read_episodes(path) == [_fake(0)]
    with pytest.warns(TornLineWarning, match="cut off"):
        recs = evaluate(plan_jobs(["replay"], ["PegInHole"], ["Oracle"], 2), tmp_path, progress=False)
    assert [r["seed"] for r in recs] == [0, 1]
    assert len(path.read_text().splitlines()) == 2 and path.read_text().endswith("\n")
    # complete but for its newline (the last write's newline lost): the record is kept
    _write(path, [_fake(0)], tail=json.dumps(_fake(1)))
    assert read_episodes(path, repair=True) == [_fake(0), _fake(1)]
    assert path.read_text() == json.dumps(_fake(0), sort_keys=True) + "\n" + json.dumps(_fake(1)) + "\n"


def test_cli_leaderboard_refuses_another_version(tmp_path, capsys):
    from umiable_bench import cli

    _write(tmp_path / EPISODES_FILE, [_fake(0, package_version="0.0.1")])
    argv = ["evaluate", "--agent", "replay", "--episodes", "1", "--workers", "1", "--task", "PegInHole",
            "--embodiment", "Oracle", "--out", str(tmp_path)]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert "error:" in err and "umiable-bench 0.0.1" in err and "Traceback" not in err
    assert cli.main(argv + ["--allow-mixed"]) == 0
    assert cli.main(argv + ["--fresh"]) == 0
    assert "moved the old results aside" in capsys.readouterr().err
    assert read_episodes(tmp_path / EPISODES_FILE)[0]["package_version"] != "0.0.1"
    with pytest.raises(SystemExit):
        cli.main(argv + ["--fresh", "--allow-mixed"])


class Faulty(Agent):
    """Holds still, but on seed 1 raises (``mode="raise"``) or kills its own process
    (``mode="die"``), and on seed 2 does so only the first time it is asked (a flaky fault:
    the retry succeeds). The flaky state lives in a file, so it survives a dead worker."""

    def __init__(self, mode: str = "raise", flag: str = "") -> None:
        self.mode, self.flag, self.seed = mode, flag, None

    def reset(self, env, seed):
        self.seed = seed
        flaky = seed == 2 and self.flag and not os.path.exists(self.flag)
        if flaky:
            open(self.flag, "w").close()
        if seed == 1 or flaky:
            if self.mode == "die":
                os._exit(3)
            raise RuntimeError(f"boom on seed {seed}")

    def act(self, obs, env):
        return hold_action(float(obs["gripper_width"][-1, 0]))


def test_the_schedule_runs_jobs_in_order_and_a_retry_alone_then_an_error_row():
    from umiable_bench.leaderboard.evaluate import RETRIES, _Schedule, plan_units

    units = plan_units(plan_jobs(["replay"], ["PegInHole"], ["Oracle"], episodes=4))
    sched = _Schedule(units, workers=2)
    running = []

    def fill():
        while (u := sched.next(len(running))) is not None:
            running.append(u)
            sched.started()

    def seeds():
        return [j.seed for u in running for j in u.jobs]

    fill()
    assert seeds() == [0, 1]  # in order, at most two in flight
    assert sched.failed(running.pop(1), "boom") == []  # seed 1 is charged and waits
    fill()
    assert seeds() == [0]  # no new job beside a pending retry
    running.pop()
    fill()
    assert seeds() == [1]  # the retry runs alone ...
    fill()
    assert len(running) == 1
    assert RETRIES == 1
    [row] = sched.failed(running.pop(), "boom again")  # ... and a second failure is its error row
    assert row["seed"] == 1 and row["success"] is None and row["error"] == "boom again"
    fill()
    assert seeds() == [2, 3] and not sched.pending()


def test_a_batch_that_fails_twice_is_split_into_its_episodes():
    from umiable_bench.leaderboard.evaluate import _Schedule, plan_units

    [a, b] = plan_units(plan_jobs(["dp"], ["PegInHole"], ["Oracle"], episodes=5), batch_envs=3)
    assert [j.seed for j in a.jobs] == [0, 1, 2] and [j.seed for j in b.jobs] == [3, 4]
    sched = _Schedule([a, b], workers=2)
    assert sched.next(0) is a
    sched.started()
    assert sched.failed(a, "boom") == []
    assert sched.next(0) is a  # alone, whole
    sched.started()
    assert sched.failed(a, "boom") == []  # spent: split, no rows yet
    order = []
    while (u := sched.next(0)) is not None:
        sched.started()
        order.append(([j.seed for j in u.jobs], u.batch_envs))
    assert order == [([0], 3), ([1], 3), ([2], 3), ([3, 4], 3)]  # each episode its own unit, then the rest
    single = plan_units(plan_jobs(["dp"], ["PegInHole"], ["Oracle"], episodes=1), batch_envs=3)[0]
    sched = _Schedule([single], workers=1)
    for _ in range(2):
        sched.next(0)
        sched.started()
        rows = sched.failed(single, "boom")
    assert rows[0]["batch_seeds"] == [0] and rows[0]["batch_envs"] == 3 and rows[0]["success"] is None


@pytest.mark.parametrize("mode,workers,executor", [("raise", 1, "process"), ("raise", 2, "process"),
                                                   ("die", 2, "process"), ("die", 2, "ray")])
@pytest.mark.slow
def test_a_failing_episode_is_retried_once_then_an_error_row_and_the_run_goes_on(tmp_path, mode, workers, executor):
    if executor == "ray":
        pytest.importorskip("ray")
    from umiable_bench.leaderboard.report import summarise

    register_agent("faulty", "test_leaderboard:Faulty")
    try:
        flag = str(tmp_path / "flaky")
        jobs = plan_jobs([("faulty", {"mode": mode, "flag": flag})], ["PegInHole"], ["Oracle"], episodes=4)
        recs = sorted(evaluate(jobs, tmp_path / "out", workers=workers, progress=False, executor=executor),
                      key=lambda r: r["seed"])
    finally:
        agent_mod.AGENTS.pop("faulty")
    assert [r["seed"] for r in recs] == [0, 1, 2, 3]  # none dropped
    bad = recs[1]
    assert bad["success"] is None and bad["agent_params"] == {"mode": mode, "flag": flag}
    assert ("boom on seed 1" if mode == "raise" else "worker process died" if executor == "process"
            else "Worker") in bad["error"]
    assert all(r["success"] is False and "error" not in r for r in recs if r["seed"] != 1), recs  # seed 2: the retry
    s = summarise(recs).iloc[0]
    assert (s.episodes, s.successes, s.errors) == (3, 0, 1)
    # the error row is on disk like any record: a resume runs nothing again
    again = evaluate(jobs, tmp_path / "out", workers=workers, progress=False)
    assert sorted(map(json.dumps, again)) == sorted(map(json.dumps, recs))


def test_agent_parameters_are_part_of_an_episodes_identity(tmp_path):
    register_agent("faulty", "test_leaderboard:Faulty")
    try:
        a = plan_jobs([("faulty", {"mode": "raise", "flag": "x"})], ["PegInHole"], ["Oracle"], episodes=1)
        b = plan_jobs([("faulty", {"flag": "x", "mode": "die"})], ["PegInHole"], ["Oracle"], episodes=1)
        assert a[0].key != b[0].key and a[0].seed == b[0].seed
        with pytest.raises(ValueError, match="must be JSON values"):
            plan_jobs([("faulty", {"mode": object()})], ["PegInHole"], ["Oracle"], episodes=1)
        with pytest.raises(ValueError, match="seed must be a non-negative int"):
            plan_jobs(["replay"], ["PegInHole"], ["Oracle"], episodes=1, seed=-1)
    finally:
        agent_mod.AGENTS.pop("faulty")


def test_the_leaderboard_runs_dp_eadp_the_refinement_and_the_ranked_sampler_where_a_checkpoint_ships(tmp_path,
                                                                                                    monkeypatch):
    """... and the open-loop replay elsewhere."""
    from umiable_bench import cli
    from umiable_bench.baselines import policy

    monkeypatch.setattr(policy, "checkpoint_path",
                        lambda t: tmp_path / f"{t}.pt" if t != "PegInHole" else policy.CHECKPOINT_DIR / "PegInHole.pt")
    jobs, missing = cli.leaderboard_jobs(["PegInHole", "RotateValve"], ["Oracle", "UAM"], episodes=2, seed=1000)
    assert missing == ["RotateValve"]
    agents = {(j.agent, j.params, j.task) for j in jobs}
    assert agents == {("dp", "", "PegInHole"), ("eadp", '{"guidance_scale":1.5}', "PegInHole"),
                      ("eadp_refine", '{"guidance_scale":1.5}', "PegInHole"), ("dp_ranked", '{"samples":8}', "PegInHole"),
                      ("replay", "", "RotateValve")}
    assert len(jobs) == 5 * 2 * 2 and {j.seed for j in jobs} == {1000, 1001}


def test_the_leaderboard_command_writes_the_dp_eadp_table(tmp_path, capsys):
    """By default under each anchor apart (OUT/PROFILE/<anchor>/, each with its report, and
    ANCHORS.md beside them with the anchor's effect); under one anchor in OUT/PROFILE itself."""
    from umiable_bench import cli

    argv = ["leaderboard", "--episodes", "1", "--workers", "1", "--task", "PegInHole", "--embodiment", "Oracle",
            "--out", str(tmp_path)]
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    assert "Profile `quick`: 1 episode per pair; seeds 1000-1000." in out
    assert "### DP / EADP success %" in out and "| PegInHole | 100/100 (100/100) |" in out
    assert "### The anchor: the measured tcp against the commanded path" in out
    for kind in ("measured", "commanded"):
        recs = read_episodes(tmp_path / "quick" / kind / EPISODES_FILE)
        assert sorted((r["agent"], r.get("guidance_scale")) for r in recs) == [("dp", 0.0), ("dp_ranked", 0.0),
                                                                               ("eadp", 1.5), ("eadp_refine", 1.5)]
        assert {r["anchor"]["kind"] for r in recs} == {kind}
        for f in ("leaderboard.csv", "LEADERBOARD.md", "success_rates.png", "dp_vs_eadp.png"):
            assert (tmp_path / "quick" / kind / f).stat().st_size > 0
    # a discussion goes into ANCHORS.md (into LEADERBOARD.md under one anchor); with every
    # episode done only the reports are rewritten
    notes = tmp_path / "notes.md"
    notes.write_text("### Why ours differ\n\nA sentence of discussion.\n")
    assert cli.main(argv + ["--notes", str(notes)]) == 0
    assert "A sentence of discussion." in (tmp_path / "quick" / "ANCHORS.md").read_text()
    assert len(read_episodes(tmp_path / "quick" / "measured" / EPISODES_FILE)) == 4
    one = ["--out", str(tmp_path / "one"), "--anchor", "measured", "--notes", str(notes)]
    assert cli.main(argv[:-2] + one) == 0
    assert "A sentence of discussion." in (tmp_path / "one" / "quick" / "LEADERBOARD.md").read_text()
    assert len(read_episodes(tmp_path / "one" / "quick" / EPISODES_FILE)) == 4
    assert cli.main(argv + ["--notes", str(tmp_path / "none.md")]) == 2
    assert "is not a file" in capsys.readouterr().err


@pytest.mark.slow
def test_ray_runs_the_same_episodes_as_the_process_pool(tmp_path):
    pytest.importorskip("ray")  # make test installs it (the test extra)
    jobs = plan_jobs(["replay"], ["PegInHole"], ["Oracle", "UR10e"], episodes=2)
    ray_recs = evaluate(jobs, tmp_path / "ray", workers=2, progress=False, executor="ray")
    pool = evaluate(jobs, tmp_path / "pool", workers=2, progress=False)
    strip = lambda rs: sorted(json.dumps(_outcome(r), sort_keys=True) for r in rs)  # noqa: E731
    assert len(ray_recs) == 4 and strip(ray_recs) == strip(pool)
    # lockstep batches too: the same units, the same records
    jobs = plan_jobs(["dp"], ["PegInHole"], ["Oracle"], episodes=3, seed=1002)
    ray_recs = evaluate(jobs, tmp_path / "ray-b", workers=2, progress=False, executor="ray", batch_envs=2)
    pool = evaluate(jobs, tmp_path / "pool-b", workers=2, progress=False, batch_envs=2)
    assert strip(ray_recs) == strip(pool) and sorted(r["batch_seeds"] for r in pool) == [[1002, 1003]] * 2 + [[1004]]
    with pytest.raises(ValueError, match="executor 'dask' is not one of"):
        evaluate(jobs, tmp_path / "x", executor="dask")


def _strip(recs, drop=()):
    """Records as sorted JSON text, without timing fields (and ``drop``)."""
    return sorted(json.dumps({k: v for k, v in _outcome(r).items() if k not in drop}, sort_keys=True) for r in recs)


def test_batched_episodes_are_a_function_of_their_seed_and_batch(tmp_path):
    from umiable_bench.leaderboard.evaluate import VersionMismatchError

    jobs = plan_jobs(["dp"], ["PegInHole"], ["Oracle"], episodes=3, seed=1002)
    a = evaluate(jobs, tmp_path / "a", workers=1, progress=False, batch_envs=2)
    by_seed = {r["seed"]: r for r in a}
    assert [by_seed[s]["batch_seeds"] for s in (1002, 1003, 1004)] == [[1002, 1003], [1002, 1003], [1004]]
    assert all(r["batch_envs"] == 2 and "error" not in r for r in a)
    write_report(a, tmp_path / "a")
    assert "Batched (--batch-envs): 3 in batches of up to 2" in (tmp_path / "a" / "LEADERBOARD.md").read_text()
    # the same episodes with two workers
    assert _strip(evaluate(jobs, tmp_path / "b", workers=2, progress=False, batch_envs=2)) == _strip(a)
    # a batch of one is the episode run alone
    alone = evaluate(jobs[2:], tmp_path / "c", progress=False)
    assert "batch_seeds" not in alone[0]
    assert _strip(alone) == _strip([by_seed[1004]], drop=("batch_envs", "batch_seeds"))
    # whether one beside another rounds otherwise than alone depends on which float32 convolution
    # kernel the CPU gets at each batch size (here it did; a batch-invariant kernel would not):
    # that is why the batch is in the record, and nothing asks it either way
    # a file holds one batch size per agent
    more = plan_jobs(["dp"], ["PegInHole"], ["Oracle"], episodes=4, seed=1002)
    with pytest.raises(VersionMismatchError, match="3 dp episode.*batch_envs 2 .*this run: 1"):
        evaluate(more, tmp_path / "a", progress=False)
    # killed while writing a batch (seed 1003's line lost): the batch runs again whole, with
    # the same batch-mates, and only the missing record is written
    path = tmp_path / "a" / EPISODES_FILE
    lines = path.read_text().splitlines()
    path.write_text("".join(x + "\n" for x in lines if json.loads(x)["seed"] != 1003))
    resumed = evaluate(jobs, tmp_path / "a", progress=False, batch_envs=2)
    assert _strip(resumed) == _strip(a) and len(path.read_text().splitlines()) == 3


def test_lockstep_needs_an_agent_that_holds_several_envs(tmp_path):
    import gymnasium as gym

    from umiable_bench.agent import make_agent, run_episodes
    from umiable_bench.leaderboard.evaluate import plan_units

    envs = [gym.make("umiable/PegInHole-Oracle-v0") for _ in range(2)]
    with pytest.raises(ValueError, match="cannot hold several envs at once"):
        run_episodes(envs, make_agent("replay"), [0, 1])
    with pytest.raises(ValueError, match="needs its own env"):
        run_episodes([envs[0], envs[0]], make_agent("dp"), [0, 1])
    with pytest.raises(ValueError, match="2 seeds for 1 envs"):
        run_episodes(envs[:1], make_agent("dp"), [0, 1])
    # the replay runs one episode at a time whatever the batch size, and says nothing of batches
    units = plan_units(plan_jobs(["replay", "dp"], ["PegInHole"], ["Oracle"], episodes=3), batch_envs=4)
    assert sorted((u.jobs[0].agent, len(u.jobs), u.batch_envs) for u in units) == [
        ("dp", 3, 4), ("replay", 1, 1), ("replay", 1, 1), ("replay", 1, 1)]
    with pytest.raises(ValueError, match="batch_envs must be a positive int, got 0"):
        evaluate(plan_jobs(["replay"], ["PegInHole"], ["Oracle"], episodes=1), tmp_path, batch_envs=0)


def test_batches_are_cut_from_the_plan_and_a_recorded_batch_is_run_again_whole():
    from umiable_bench.leaderboard.evaluate import Unit, _Schedule, plan_units

    jobs = plan_jobs(["dp"], ["PegInHole"], ["Oracle"], episodes=10)

    def rec(seed, batch):
        return {"agent": "dp", "task": "PegInHole", "embodiment": "Oracle", "seed": seed, "batch_envs": 4,
                "batch_seeds": batch}

    def cut(records):
        return [([j.seed for j in u.jobs], list(u.write)) for u in plan_units(jobs, 4, records)]

    assert cut([]) == [([0, 1, 2, 3], [0, 1, 2, 3]), ([4, 5, 6, 7], [4, 5, 6, 7]), ([8, 9], [8, 9])]
    # five episodes done by a shorter plan (batches 0-3 and 4): seeds 5-7 still run beside 4,
    # as a fresh run of this plan has them, and 4 is not written again
    quick = [rec(s, [0, 1, 2, 3]) for s in range(4)] + [rec(4, [4])]
    assert cut(quick) == [([4, 5, 6, 7], [5, 6, 7]), ([8, 9], [8, 9])]
    # a batch part-written (seed 1's record lists 0-3): it runs again whole for 0, 2, 3
    assert cut([rec(1, [0, 1, 2, 3])]) == [([0, 1, 2, 3], [0, 2, 3]), ([4, 5, 6, 7], [4, 5, 6, 7]), ([8, 9], [8, 9])]
    # ... and split after two failures, only the jobs left to write become units
    [unit] = [u for u in plan_units(jobs, 4, [rec(1, [0, 1, 2, 3])]) if u.jobs[0].seed == 0]
    sched = _Schedule([unit], workers=1)
    for _ in range(2):
        sched.next(0)
        sched.started()
        assert sched.failed(unit, "boom") == []
    assert sched.queue[::-1] == [Unit((j,), 4) for j in jobs if j.seed in (0, 2, 3)]


class FaultyBatch(Faulty):
    """:class:`Faulty` that holds several envs at once (its faults come at reset, per seed)."""

    multi_env = True

    def describe(self, env=None):
        return {}


@pytest.mark.slow
@pytest.mark.parametrize("mode,workers", [("raise", 1), ("die", 2)])
def test_a_failing_batch_is_retried_then_split_so_only_the_bad_episode_is_an_error_row(tmp_path, mode, workers):
    register_agent("faulty_batch", "test_leaderboard:FaultyBatch")
    try:
        jobs = plan_jobs([("faulty_batch", {"mode": mode, "flag": str(tmp_path / "flaky")})], ["PegInHole"],
                         ["Oracle"], episodes=4)
        recs = sorted(evaluate(jobs, tmp_path / "out", workers=workers, progress=False, batch_envs=2),
                      key=lambda r: r["seed"])
    finally:
        agent_mod.AGENTS.pop("faulty_batch")
    # seed 1 always fails: its batch [0, 1] fails twice and is split; seed 0 then runs alone,
    # seed 1 alone fails twice more and is the one error row. Seed 2 fails once (flaky): its
    # batch's retry, whole, succeeds. (In a pool a death charges every unit in flight, so
    # there batch [2, 3] may also be charged for seed 1's death, spend its attempts and be
    # split; which happens depends on timing, not on the episodes.)
    assert [r["seed"] for r in recs] == [0, 1, 2, 3]
    assert [r["batch_seeds"] for r in recs[:2]] == [[0], [1]]
    assert [r["batch_seeds"] for r in recs[2:]] in ([[2, 3], [2, 3]], *([[[2], [3]]] if workers > 1 else []))
    assert [r["success"] for r in recs] == [False, None, False, False] and "error" in recs[1]


def test_a_worker_keeps_envs_per_pair_and_keyword_arguments(monkeypatch):
    """A worker makes an env once per pair and keyword arguments and reuses it: a run under
    another anchor plays on its own envs, not on the other run's cached ones."""
    from umiable_bench.leaderboard import executors

    monkeypatch.setattr(executors, "_ENV_CACHE", {})
    made = {}
    for anchor in ("measured", "commanded", "measured"):
        env = executors._envs("PegInHole", "Oracle", 1, {"anchor": anchor})[0].unwrapped
        assert env.anchor.kind == anchor
        assert made.setdefault(anchor, env) is env  # one env per setting, reused
    assert made["measured"] is not made["commanded"]
