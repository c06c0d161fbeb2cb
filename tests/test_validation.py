"""Validation apart from test: the validation embodiment is none of the 16 envs unless asked
for, it lags and drifts, and the validation runner refuses test seeds.

The embodiment registers itself on import, so what imports it runs in a subprocess: this
process's registry stays the suite's 16 envs for the other tests."""
import subprocess
import sys

import pytest

from umiable_bench.leaderboard import validate


def test_validation_seeds_only():
    validate.check_seeds(2000, 100)
    for seed, n in ((1000, 30), (1990, 20), (2090, 20), (0, 1)):
        with pytest.raises(ValueError, match="not all validation seeds"):
            validate.check_seeds(seed, n)
    r = subprocess.run([sys.executable, "-m", "umiable_bench.leaderboard.validate", "--task", "PegInHole",
                        "--seed", "1000", "--episodes", "30"], capture_output=True, text=True)
    assert r.returncode == 2 and "1000..1029 are not all validation seeds" in r.stderr


SCRIPT = r"""
import numpy as np, gymnasium as gym
import umiable_bench
from umiable_bench import registry
assert "LaggyOracle" not in registry.EMBODIMENTS and len(registry.env_ids()) == 16
import umiable_bench.embodiments.validation as v
assert "LaggyOracle" in registry.EMBODIMENTS
from conftest import hold_action
errs = {}
for emb in ("Oracle", "LaggyOracle"):
    env = gym.make(f"umiable/PegInHole-{emb}-v0")
    obs, _ = env.reset(seed=2000)
    a = hold_action(float(obs["gripper_width"][-1, 0]))
    a[:, 0] += 0.1  # a 10 cm step in x, held
    e = []
    for _ in range(4):
        obs, r, term, trunc, info = env.step(a)
        e.append(info["tracking_error"])
    errs[emb] = e
print(errs)
# the lag: tens of mm behind right after the step, then the drift of about a centimetre
assert errs["Oracle"][0] < 0.005 and errs["LaggyOracle"][0] > 0.015
assert all(0.001 < x < 0.04 for x in errs["LaggyOracle"][2:])
"""


def test_the_validation_embodiment_lags_drifts_and_is_registered_only_on_request(tmp_path):
    import os
    from pathlib import Path

    tests = Path(__file__).resolve().parent
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tests), os.environ.get("PYTHONPATH", "")])}
    r = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env, cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr


# ------------------------------------------- validate is as strict as evaluate (issue 32 item 5)
CASES = r"""
import contextlib, io, json, sys
from umiable_bench.leaderboard import validate
out = []
for argv in json.loads(sys.argv[1]):
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        try:
            rc = validate.main(argv)
        except SystemExit as e:
            rc = e.code
    out.append([rc, err.getvalue()])
print(json.dumps(out))
"""


def _validate_cases(tmp_path, argvs):
    """``validate.main`` on each argv in one subprocess (it registers LaggyOracle): ``[(rc, stderr)]``."""
    import json

    r = subprocess.run([sys.executable, "-c", CASES, json.dumps(argvs)], capture_output=True, text=True,
                       cwd=tmp_path, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_validate_refuses_what_evaluate_refuses_in_one_line(tmp_path):
    from umiable_bench.baselines.policy import checkpoint_path

    peg = ["--task", "PegInHole", "--episodes", "1", "--embodiment", "Oracle", "--workers", "1",
           "--out", str(tmp_path / "v")]
    cases = [(["--agent", "eadp", "--guidance-scale", "nan"],
              "a guidance scale must be a finite number >= 0, got 'nan'"),
             (["--agent", "eadp", "--guidance-scale", "-1"], "a guidance scale must be a finite number >= 0, got '-1'"),
             (["--agent", "eadp", "--guided-steps", "0"], "--guided-steps: expected a positive integer, got 0"),
             (["--agent", "eadp", "--guidance-mode", "bogus"], "invalid choice: 'bogus'"),
             (["--agent", "eadp", "--agent-param", "clip=[0,0.005]"], "--agent-param is for agents other than"),
             (["--agent", "eadp", "--agent-param", "guided_steps=0"], "--agent-param is for agents other than"),
             (["--agent", "dp", "--agent-param", "guided_steps=0"], "--agent-param is for agents other than"),
             (["--agent-param", "mode=bogus"], "--agent-param is for agents other than"),
             (["--agent", "dp", "--guided-steps", "2"], "--guided-steps is EADP's, but the agents are dp"),
             (["--agent", "dp", "--guidance-scale", "1"], "--guidance-scale is EADP's, but the agents are dp"),
             (["--agent", "dpp"], "unknown agent 'dpp'"),
             (["--episodes", "0"], "expected a positive integer, got 0"),
             (["--checkpoint", str(checkpoint_path("PickAndPlace"))],
              "validate: error: agent dp {\"checkpoint\":"),
             (["--agent", "eadp", "--checkpoint", str(checkpoint_path("PickAndPlace"))],
              "trained for task 'PickAndPlace', not 'PegInHole'"),
             (["--agent", "replay", "--agent-param", "speed=2"], "unexpected keyword argument 'speed'")]
    results = _validate_cases(tmp_path, [[*peg, *argv] for argv, _ in cases])
    for (argv, expect), (rc, err) in zip(cases, results):
        last = err.strip().splitlines()[-1]
        assert rc == 2 and "Traceback" not in err and expect in last, (argv, rc, err)
        if not last.startswith("python -m umiable_bench.leaderboard.validate: error: argument"):  # argparse's
            assert len(err.strip().splitlines()) == 1 and last.startswith("validate: error: "), (argv, err)
    assert not (tmp_path / "v" / "episodes.jsonl").exists() or not (tmp_path / "v" / "episodes.jsonl").read_text()


def test_validate_refuses_an_out_of_test_seed_results(tmp_path):
    import json

    from umiable_bench import provenance, registry

    h = provenance.config_hash(registry.make_task("PegInHole"), registry.make_embodiment("Oracle"))

    def rec(seed):
        return {"agent": "replay", "task": "PegInHole", "embodiment": "Oracle", "seed": seed, "success": True,
                "tracking_error_mean": 0.0, "tracking_error_max": 0.0, **provenance.stamp(h)}

    folders = {"test": [1000, 1001], "mixed": [2000, 1029], "train": [5]}
    for name, seeds in folders.items():
        (tmp_path / name).mkdir()
        (tmp_path / name / "episodes.jsonl").write_text("".join(json.dumps(rec(s)) + "\n" for s in seeds))
    before = {n: (tmp_path / n / "episodes.jsonl").read_bytes() for n in folders}
    argv = ["--task", "PegInHole", "--agent", "replay", "--episodes", "1", "--embodiment", "Oracle",
            "--workers", "1"]
    results = _validate_cases(tmp_path, [[*argv, "--out", str(tmp_path / n)] for n in folders]
                              + [[*argv, "--out", str(tmp_path / n), "--fresh"] for n in ("test",)]
                              + [[*argv, "--out", str(tmp_path / "ok")]] * 2)
    for (name, seeds), (rc, err) in zip([*folders.items(), ("test", [1000, 1001])], results):
        outside = ", ".join(str(s) for s in sorted(seeds) if not 2000 <= s <= 2099)
        assert rc == 2 and err.strip().splitlines() == [
            f"validate: error: --out {tmp_path / name} holds results of seeds outside validation's 2000..2099 "
            f"({outside} in {tmp_path / name / 'episodes.jsonl'}): validation episodes are not added to them; "
            "choose another --out"], err
    assert {n: (tmp_path / n / "episodes.jsonl").read_bytes() for n in folders} == before
    assert sorted(p.name for p in (tmp_path / "test").iterdir()) == ["episodes.jsonl"]
    # a folder of validation results is resumed, as before
    (rc1, err1), (rc2, err2) = results[-2:]
    assert rc1 == 0 and rc2 == 0, (err1, err2)
    assert "1 of 1 episode already done" in err2
    assert (tmp_path / "ok" / "validation.json").is_file()
