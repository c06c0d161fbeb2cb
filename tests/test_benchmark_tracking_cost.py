"""benchmarks/tracking_cost.py: the parts of the control step it prints are parts of that step.

Run in a subprocess: the benchmark pins torch and BLAS to one thread on import."""
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = r"""
import json, sys
sys.path.insert(0, "benchmarks")
import gymnasium as gym, numpy as np
import tracking_cost as tc
from umiable_bench.reference import Reference

env = gym.make("umiable/PegInHole-UAM-v0")
env.reset(seed=0)
u = env.unwrapped
a = tc.random_actions(1, np.random.default_rng(0), speed=0.2)[0].numpy().astype(float)
ref = Reference.from_action(u.embodiment.ee_pose(u.data), a, 0.0)
stats = tc.control_step(u.embodiment, u.model, u.data, ref, 30)
print(json.dumps({"stats": stats, "lines": tc.control_lines(stats),
                  "unwrapped": [n for n, *_ in tc.STEP_PARTS if "." not in n and n in vars(u.embodiment)]}))
"""


def test_the_control_steps_parts_are_timed_inside_it_and_add_up_to_at_most_it():
    r = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    stats, lines = out["stats"], out["lines"]
    parts = stats["parts"]
    assert parts, "the UAM's step called none of the parts"
    top = [v for v in parts.values() if v["parent"] is None]
    assert sum(v["mean_us"] for v in top) <= stats["mean_us"]
    for path, v in parts.items():
        if v["parent"] is not None:
            inner = sum(c["mean_us"] for c in parts.values() if c["parent"] == v["parent"])
            assert inner <= parts[v["parent"]]["mean_us"], (path, parts)
        assert 1 <= v["steps"] <= stats["steps"]
    assert lines[0].startswith("one control step: ") and "median of 30" in lines[0]
    assert lines[1].startswith("  of which, timed inside the same steps (means per step): ")
    assert out["unwrapped"] == []  # the timers are taken off again
