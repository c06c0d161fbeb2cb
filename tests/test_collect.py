"""``umiable collect``: the zarr replay buffer and its atomic write."""
import subprocess
import sys

import numpy as np
import pytest

from umiable_bench import collect as collect_mod
from umiable_bench.replay_buffer import load_replay_buffer


def test_collect_writes_dp_layout(tmp_path):
    out = tmp_path / "PegInHole.zarr"
    s = collect_mod.collect("PegInHole", 3, out, progress=False)
    assert s["successful"] == 3
    buf = load_replay_buffer(out)
    assert buf.n_episodes == 3
    assert (out / "data").is_dir() and (out / "meta").is_dir()
    for k in ("ee_pos", "ee_rot6d", "gripper_width", "keypoints", "ee_pose_world",
              "action_pose_world", "action_gripper_width", "time"):
        assert buf.data[k].shape[0] == buf.n_steps
    np.testing.assert_array_equal(buf.meta["episode_seed"], [0, 1, 2])
    ep = buf.episode(1)
    assert ep["time"][0, 0] == 0.0
    np.testing.assert_allclose(np.diff(ep["time"][:, 0]), 0.1, atol=1e-5)
    # the measured pose follows the commanded one on the Oracle
    err = np.linalg.norm(ep["ee_pose_world"][:, :3] - ep["action_pose_world"][:, :3], axis=1)
    assert np.median(err) < 0.003
    assert buf.attrs["task"] == "PegInHole" and len(buf.attrs["strategies"]) >= 1


def test_interrupted_collect_leaves_nothing(tmp_path, monkeypatch):
    import umiable_bench.tasks.demonstrator as demo

    real = demo.run_demo
    calls = {"n": 0}

    def flaky(env, seed, **kw):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(env, seed, **kw)

    monkeypatch.setattr(demo, "run_demo", flaky)
    out = tmp_path / "x.zarr"
    with pytest.raises(KeyboardInterrupt):
        collect_mod.collect("PegInHole", 5, out, progress=False)
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []


def test_cli_collect_and_bad_arguments(tmp_path):
    out = tmp_path / "p.zarr"
    r = subprocess.run([sys.executable, "-m", "umiable_bench.cli", "collect", "--task", "PegInHole",
                        "--episodes", "2", "--out", str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "2/2 successful" in r.stdout and "%" in r.stderr  # tqdm's progress bar
    assert load_replay_buffer(out).n_episodes == 2
    r = subprocess.run([sys.executable, "-m", "umiable_bench.cli", "collect", "--task", "Juggle",
                        "--episodes", "2", "--out", str(out)], capture_output=True, text=True)
    assert r.returncode == 2 and "Juggle" in r.stderr
    r = subprocess.run([sys.executable, "-m", "umiable_bench.cli", "replay", "--embodiment", "Spot"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "unknown embodiment 'Spot'" in r.stderr
    r = subprocess.run([sys.executable, "-m", "umiable_bench.cli", "collect", "--task", "PegInHole",
                        "--episodes", "-3", "--out", str(out)], capture_output=True, text=True)
    assert r.returncode == 2 and "positive integer" in r.stderr
