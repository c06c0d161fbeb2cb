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
