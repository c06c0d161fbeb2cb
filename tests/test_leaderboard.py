"""The leaderboard: resumable (nothing lost or repeated after a kill), deterministic, reported."""
import json
import os
import signal
import subprocess
import sys
import time

import pytest

from umiable_bench.leaderboard.evaluate import EPISODES_FILE, evaluate, plan_jobs, read_episodes
from umiable_bench.leaderboard.report import write_report


def _keys(records):
    return [(r["agent"], r["task"], r["embodiment"], r["seed"]) for r in records]


def test_resume_after_torn_write_loses_and_repeats_nothing(tmp_path):
    jobs = plan_jobs(["replay"], ["PegInHole"], ["Oracle"], episodes=4)
    full = evaluate(jobs, tmp_path / "full", progress=False)
    part = tmp_path / "part"
    evaluate(jobs[:2], part, progress=False)
    with open(part / EPISODES_FILE, "a") as f:
        f.write('{"agent": "replay", "task": "PegIn')  # killed mid-write
    resumed = evaluate(jobs, part, progress=False)
    assert sorted(_keys(resumed)) == sorted(_keys(full))
    assert len(set(_keys(resumed))) == 4
    by_key = {k: r for k, r in zip(_keys(full), full)}
    for k, r in zip(_keys(resumed), resumed):
        assert r == by_key[k]  # same seed, same episode
    lines = (part / EPISODES_FILE).read_text().splitlines()
    assert len(lines) == 4 and all(json.loads(x) for x in lines)


def test_killed_leaderboard_resumes(tmp_path):
    out = tmp_path / "lb"
    cmd = [sys.executable, "-m", "umiable_bench.cli", "leaderboard", "--episodes", "6", "--workers", "1",
           "--task", "PegInHole,RotateValve", "--embodiment", "Oracle", "--out", str(out)]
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
    assert sorted(a, key=key) == sorted(b, key=key)


def test_report_and_bad_input(tmp_path):
    jobs = plan_jobs(["replay"], ["PegInHole"], ["Oracle"], episodes=2)
    recs = evaluate(jobs, tmp_path, progress=False)
    summary, md = write_report(recs, tmp_path)
    assert summary.iloc[0].success_rate == pytest.approx(sum(r["success"] for r in recs) / 2)
    assert "| PegInHole |" in md
    with pytest.raises(ValueError, match="unknown agent 'DPX'"):
        plan_jobs(["DPX"], ["PegInHole"], ["Oracle"], 1)
    with pytest.raises(ValueError, match="episodes must be a positive int, got 0"):
        plan_jobs(["replay"], ["PegInHole"], ["Oracle"], 0)
