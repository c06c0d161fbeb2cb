"""The same seed gives the same episode in every process, to the last bit.

ProxSuite's solutions differ between processes in their last bits for identical inputs (its
vectorised reductions depend on where its buffers land), and a contact-rich episode turns
such a difference into another outcome; the UAM's command is quantised below the solver's
tolerance to stop that (``embodiments/uam/robot.py``). OpenAndRetrieve seed 22 on the UAM ended
either way in about half of fresh processes before.
"""
import subprocess
import sys

import pytest

SCRIPT = """
import sys, numpy as np, gymnasium as gym, umiable_bench
from umiable_bench.tasks.demonstrator import run_demo
env = gym.make(sys.argv[1])
r = run_demo(env, int(sys.argv[2]), record=False)
d = env.unwrapped.data
print(r.success, np.concatenate([d.qpos, d.qvel]).tobytes().hex())
"""


@pytest.mark.slow
@pytest.mark.parametrize("env_id,seed", [("umiable/OpenAndRetrieve-UAM-v0", 22)])
def test_an_episode_is_identical_in_fresh_processes(env_id, seed):
    outs = {subprocess.run([sys.executable, "-c", SCRIPT, env_id, str(seed)], check=True,
                           capture_output=True, text=True).stdout.strip() for _ in range(3)}
    assert len(outs) == 1, [o[:60] for o in outs]
