"""The demonstrations' hand (``embodiments/hand.py``): a force-limited hold of the gripper that
tracks in free space as a hand does and presses on the world with tens of newtons, where the
Oracle's weld pushes with a kilonewton; it is none of the 16 envs unless imported.

It registers itself on import, so what imports it runs in a subprocess: this process's
registry stays the suite's 16 envs for the other tests."""
import os
import subprocess
import sys
from pathlib import Path

SCRIPT = r"""
import numpy as np, gymnasium as gym
import umiable_bench
from umiable_bench import registry
from umiable_bench.agent import make_agent
from umiable_bench.env import UmiEnv
assert "Hand" not in registry.EMBODIMENTS and len(registry.env_ids()) == 16
from umiable_bench.embodiments.hand import contact_force, FORCE_LIMIT, TORQUE_LIMIT
assert "Hand" in registry.EMBODIMENTS
from conftest import hold_action

# free space: a 10 cm step, then held; the hand lags by millimetres, not centimetres
env = gym.make("umiable/PegInHole-Hand-v0")
obs, _ = env.reset(seed=2000)
a = hold_action(float(obs["gripper_width"][-1, 0]))
a[:, 0] += 0.1
errs = []
for _ in range(3):
    obs, r, term, trunc, info = env.step(a)
    errs.append(info["tracking_error"])
print("free space", errs)
assert errs[0] < 0.02 and max(errs[1:]) < 0.004, errs

# contact: the demonstration of a seed where the Oracle's housing presses on the door panel
peak, ok = {}, {}
for emb in ("Hand", "Oracle"):
    env = UmiEnv("OpenAndRetrieve", emb)
    gripper = {int(g) for g in env.gripper.geoms}
    forces = []
    step = env.embodiment.physics_step
    def counted(model, data, n, step=step):
        step(model, data, n)
        forces.append(contact_force(model, data, gripper))
    env.embodiment.physics_step = counted
    obs, _ = env.reset(seed=2001)
    agent = make_agent("replay")
    agent.reset(env, 2001)
    success = False
    while True:
        obs, _, term, trunc, info = env.step(agent.act(obs, env))
        success = success or bool(info["success"])
        if term or trunc or agent.finished(env):
            break
    peak[emb], ok[emb] = max(forces), success
print("peak contact force", peak, ok)
assert ok["Hand"] and ok["Oracle"]
# the hand's springs (at most sqrt(3) x the per-axis limit) and the fingers' squeeze (2 x 20 N)
assert peak["Hand"] < np.sqrt(3) * FORCE_LIMIT + 40.0, peak
assert peak["Oracle"] > 500.0, peak
"""


def test_the_hand_tracks_free_space_presses_with_tens_of_newtons_and_is_registered_only_on_request(tmp_path):
    tests = Path(__file__).resolve().parent
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tests), os.environ.get("PYTHONPATH", "")])}
    r = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env, cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
