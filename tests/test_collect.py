"""``umiable collect``: the zarr replay buffer, what it holds, and that no dataset is lost or
clobbered (refusals, durable episodes, resume after SIGINT / SIGTERM / SIGKILL)."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import same_buffer
from umiable_bench import cli
from umiable_bench import collect as collect_mod
from umiable_bench import geometry as geo
from umiable_bench.env import ACTION_HORIZON, PREDICTION_HORIZON
from umiable_bench.replay_buffer import load_replay_buffer
from umiable_bench.replay_writer import ResumeMismatchError, staging_path

# PegInHole has the shortest demonstrations (4-5 env steps, ~0.1 s each to collect).
TASK = "PegInHole"


def _pose(pq: np.ndarray) -> np.ndarray:
    pq = pq.astype(np.float64)
    return geo.pq_to_pose(pq[..., :3], pq[..., 3:])


def test_collect_writes_dp_layout(tmp_path):
    out = tmp_path / "PegInHole.zarr"
    s = collect_mod.collect(TASK, 3, out, progress=False)
    assert s["successful"] == 3
    buf = load_replay_buffer(out)
    assert buf.n_episodes == 3
    assert (out / "data").is_dir() and (out / "meta").is_dir()
    shapes = {"ee_pos": (3,), "ee_rot6d": (6,), "gripper_width": (1,), "keypoints": (4, 3),
              "ee_pose_world": (7,), "action_pose_world": (7,), "command_pose_world": (7,),
              "action_gripper_width": (1,), "time": (1,)}
    assert set(buf.data) == set(shapes)
    for k, shape in shapes.items():
        assert buf.data[k].shape == (buf.n_steps, *shape) and buf.data[k].dtype == np.float32, k
    assert {k: v.dtype for k, v in buf.meta.items()} == {"episode_seed": np.int64, "strategy": np.int64}
    assert buf.episode_ends.dtype == np.int64
    np.testing.assert_array_equal(buf.meta["episode_seed"], [0, 1, 2])
    assert set(buf.meta["strategy"]) <= set(range(len(buf.attrs["strategies"])))
    ep = buf.episode(1)
    np.testing.assert_allclose(ep["time"][0, 0], 0.0, atol=1e-9)
    np.testing.assert_allclose(np.diff(ep["time"][:, 0]), 0.1, atol=1e-5)
    # the measured pose follows the commanded one on the Oracle
    err = np.linalg.norm(ep["ee_pose_world"][:, :3] - ep["command_pose_world"][:, :3], axis=1)
    assert np.median(err) < 0.003
    assert buf.attrs["demo_style"]["name"] == "dart"  # the default
    assert buf.attrs["task"] == TASK and len(buf.attrs["strategies"]) >= 1
    assert buf.attrs["episodes_attempted"] == 3 and buf.attrs["episodes_successful"] == 3
    assert buf.attrs["quat"] == "wxyz"


def test_store_frames_are_as_the_readme_says(tmp_path):
    """Quaternions are unit wxyz with w >= 0; ee_pos / ee_rot6d are the tcp pose relative to
    the episode's first frame (in that frame), i.e. inv(T_world[0]) @ T_world[i]."""
    out = tmp_path / "p.zarr"
    collect_mod.collect(TASK, 2, out, progress=False)
    buf = load_replay_buffer(out)
    for k in ("ee_pose_world", "action_pose_world"):
        q = buf.data[k][:, 3:]
        np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-6)
        assert (q[:, 0] >= 0).all()
    for i in range(buf.n_episodes):
        ep = buf.episode(i)
        T = _pose(ep["ee_pose_world"])
        rel = geo.pose_inv(T[0])[None] @ T
        np.testing.assert_allclose(ep["ee_pos"], rel[:, :3, 3], atol=2e-6)
        np.testing.assert_allclose(ep["ee_rot6d"], geo.mat_to_rot6d(rel[:, :3, :3]), atol=2e-6)
        # the first frame is the identity, to float32 rounding of the world-frame numbers it
        # came from (inv(T0) @ T0 need not be exactly I: FMA and BLAS kernels differ by CPU);
        # a wrong frame would be off by centimetres
        eps = np.finfo(np.float32).eps * max(1.0, float(np.abs(T[0][:3, 3]).max()))
        np.testing.assert_allclose(ep["ee_pos"][0], 0.0, rtol=0, atol=eps)
        np.testing.assert_allclose(ep["ee_rot6d"][0], geo.mat_to_rot6d(np.eye(3)), rtol=0, atol=eps)


@pytest.mark.parametrize("style", ["clean", "dart"])
def test_stored_actions_give_the_env_actions(tmp_path, monkeypatch, style):
    """The env action the demonstrator sent at each step is ``relative_action`` of the
    stored absolute poses at that step's first frame (with a ``dart`` style, of the commanded
    poses: the labels are the plan's), and the observation the env returned there is the
    stored frames i-1 and i (as the README says)."""
    from umiable_bench.tasks.perturb import DemoStyle

    import umiable_bench.tasks.demonstrator as demo
    from umiable_bench.env import UmiEnv

    sent: list[list[np.ndarray]] = []
    seen: list[list[dict]] = []
    real, real_reset, real_step = demo.action_from_plan, UmiEnv.reset, UmiEnv.step

    def recording(plan, t_now, T_now):
        a = real(plan, t_now, T_now)
        if abs(t_now) < 1e-9:  # the plan's first call
            sent.append([])
        sent[-1].append(a)
        return a

    def reset(self, *, seed=None, options=None):
        obs, info = real_reset(self, seed=seed, options=options)
        seen.append([obs])
        return obs, info

    def step(self, action):
        out = real_step(self, action)
        seen[-1].append(out[0])
        return out

    monkeypatch.setattr(demo, "action_from_plan", recording)
    monkeypatch.setattr(UmiEnv, "reset", reset)
    monkeypatch.setattr(UmiEnv, "step", step)
    out = tmp_path / "p.zarr"
    collect_mod.collect(TASK, 3, out, progress=False, style=DemoStyle(style))
    buf = load_replay_buffer(out)
    assert buf.n_episodes == len(sent) == 3
    checked = 0
    for i, actions in enumerate(sent):
        ep = dict(buf.episode(i))
        same = np.array_equal(ep["action_pose_world"], ep["command_pose_world"])
        assert same == (style == "clean")
        ep["action_pose_world"] = ep["command_pose_world"]
        n = ep["time"].shape[0]
        for step, a in enumerate(actions):
            f = step * ACTION_HORIZON  # a step's first frame: 8 frames (0.8 s) per step
            np.testing.assert_allclose(ep["time"][f, 0], 0.1 * f, atol=1e-5)
            for k, v in seen[i][step].items():  # the env's obs: frames f-1, f (f, f at reset)
                np.testing.assert_array_equal(v, ep[k][[max(f - 1, 0), f]], err_msg=k)
            got = collect_mod.relative_action(ep, f, PREDICTION_HORIZON)
            assert got.shape == (PREDICTION_HORIZON, 10)
            if f + PREDICTION_HORIZON < n:  # 16 stored frames ahead (else they repeat the last)
                np.testing.assert_allclose(got, a, atol=2e-5)
                checked += 1
            else:  # the waypoints still inside the episode agree all the same
                k = n - 1 - f
                np.testing.assert_allclose(got[:k], a[:k], atol=2e-5)
    assert checked >= 3
    with pytest.raises(IndexError):
        collect_mod.relative_action(buf.episode(0), 10_000)


def test_existing_dataset_is_refused_unless_overwrite(tmp_path, capsys):
    out = tmp_path / "p.zarr"
    collect_mod.collect(TASK, 4, out, progress=False)
    before = load_replay_buffer(out)
    with pytest.raises(FileExistsError, match=rf"{out}.*4 episodes.*--overwrite"):
        collect_mod.collect(TASK, 2, out, progress=False)
    rc = cli.main(["collect", "--task", TASK, "--episodes", "2", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 1 and str(out) in err and "4 episodes" in err and "Traceback" not in err
    same_buffer(load_replay_buffer(out), before)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.zarr"]
    rc = cli.main(["collect", "--task", TASK, "--episodes", "2", "--out", str(out), "--overwrite"])
    assert rc == 0 and "2/2 successful" in capsys.readouterr().out
    assert load_replay_buffer(out).n_episodes == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.zarr"]


def test_unwritable_output_fails_before_the_first_episode(readonly_dir, monkeypatch, capsys):
    from umiable_bench import agent as agent_mod

    def no_episodes(*a, **kw):
        raise AssertionError("an episode ran before the output was checked")

    monkeypatch.setattr(agent_mod, "run_episode", no_episodes)
    out = readonly_dir / "p.zarr"
    with pytest.raises(OSError, match=rf"cannot write the replay buffer {out}"):
        collect_mod.collect(TASK, 3, out, progress=False)
    rc = cli.main(["collect", "--task", TASK, "--episodes", "3", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 1 and f"cannot write the replay buffer {out}" in err and "Traceback" not in err
    assert not out.exists() and not staging_path(out).exists()


def test_interrupted_collect_resumes_to_the_same_dataset(tmp_path, monkeypatch):
    """An interruption keeps the finished episodes; other arguments refuse to resume; the
    same arguments finish it, equal to an uninterrupted run (seed 1 fails and is not redone)."""
    from umiable_bench import agent as agent_mod

    real = agent_mod.run_episode
    calls = []

    def flaky(env, agent, seed, **kw):
        calls.append(seed)
        if len(calls) == 4 and interrupt:
            raise KeyboardInterrupt
        r = real(env, agent, seed, **kw)
        if seed == 1:
            r.success = False
        return r

    monkeypatch.setattr(agent_mod, "run_episode", flaky)
    interrupt = False
    ref = tmp_path / "ref.zarr"
    collect_mod.collect(TASK, 5, ref, progress=False)

    interrupt, calls = True, []
    out = tmp_path / "x.zarr"
    with pytest.raises(collect_mod.CollectionInterrupted) as e:
        collect_mod.collect(TASK, 5, out, progress=False)
    partial = staging_path(out)
    assert (e.value.saved, e.value.path, e.value.exit_code) == (2, partial, 130)
    assert str(e.value) == f"interrupted: 2 episodes saved in {partial}; rerun the same command to resume"
    assert not out.exists() and partial.is_dir()

    def files():
        return {p.relative_to(partial): p.read_bytes() for p in partial.rglob("*") if p.is_file()}

    snapshot = files()
    for kw, what in ((dict(task="RotateValve"), "--task PegInHole"), (dict(seed=1), "--seed 0"),
                     (dict(obs_mode="rgb"), "--obs-mode state")):
        args = {"task": TASK, **kw}
        with pytest.raises(ResumeMismatchError, match=rf"{partial}.*2 episodes saved.*{what}"):
            collect_mod.collect(args.pop("task"), 5, out, progress=False, **args)
    with pytest.raises(ResumeMismatchError, match="already attempted 3 seeds"):
        collect_mod.collect(TASK, 2, out, progress=False)
    assert files() == snapshot  # the refusals changed nothing

    interrupt, calls = False, []
    s = collect_mod.collect(TASK, 5, out, progress=False)
    assert calls == [3, 4]  # seeds 0-2 (1 failed) were done: none lost, none repeated
    assert (s["resumed"], s["successful"], s["attempted"]) == (3, 4, 5)
    same_buffer(load_replay_buffer(out), load_replay_buffer(ref))
    np.testing.assert_array_equal(load_replay_buffer(out).meta["episode_seed"], [0, 2, 3, 4])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ref.zarr", "x.zarr"]


def test_sigterm_saves_the_finished_episodes(tmp_path, monkeypatch):
    """SIGTERM mid-episode stops at once; one arriving while an episode is being committed waits
    for the commit. Either way the finished episodes are saved, and the handlers restored."""
    from umiable_bench import agent as agent_mod
    from umiable_bench.replay_writer import ReplayBufferWriter

    real_add = ReplayBufferWriter.add_episode

    def add_then_die(self, *a, **kw):
        if self.n_episodes == 1:
            os.kill(os.getpid(), signal.SIGTERM)  # arrives during the commit of episode 2
        return real_add(self, *a, **kw)

    monkeypatch.setattr(ReplayBufferWriter, "add_episode", add_then_die)
    out = tmp_path / "t.zarr"
    with pytest.raises(collect_mod.CollectionInterrupted) as e:
        collect_mod.collect(TASK, 5, out, progress=False)
    assert (e.value.signum, e.value.saved, e.value.exit_code) == (signal.SIGTERM, 2, 143)
    assert str(e.value).startswith("terminated: 2 episodes saved in ")
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
    monkeypatch.undo()

    real = agent_mod.run_episode

    def die_in_episode(env, agent, seed, **kw):
        if seed == 3:
            os.kill(os.getpid(), signal.SIGTERM)
        return real(env, agent, seed, **kw)

    monkeypatch.setattr(agent_mod, "run_episode", die_in_episode)
    with pytest.raises(collect_mod.CollectionInterrupted) as e:
        collect_mod.collect(TASK, 5, out, progress=False)
    assert (e.value.signum, e.value.saved) == (signal.SIGTERM, 3)
    monkeypatch.undo()
    collect_mod.collect(TASK, 6, out, progress=False)  # a larger --episodes extends it
    np.testing.assert_array_equal(load_replay_buffer(out).meta["episode_seed"], [0, 1, 2, 3, 4, 5])


def _committed(partial: Path) -> int:
    try:
        return json.loads((partial / ".zattrs").read_text())["_writer"]["episodes"]
    except (OSError, ValueError, KeyError):
        return 0


def _run_until(cmd: list[str], partial: Path, episodes: int, sig: int, timeout: float = 120.0):
    """Start ``cmd``, send ``sig`` once ``episodes`` episodes are committed, return the process."""
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + timeout
    while _committed(partial) < episodes:
        assert p.poll() is None, f"finished before the signal: {p.communicate()}"
        assert time.monotonic() < deadline, "no progress"
        time.sleep(0.02)
    p.send_signal(sig)
    p.stdout_text, p.stderr_text = p.communicate(timeout=timeout)
    return p


@pytest.mark.slow
def test_killed_collect_resumes_to_an_uninterrupted_run(tmp_path):
    """The real thing: `umiable collect` is stopped by SIGINT, then by SIGKILL, and rerun each
    time with the same command; the result equals an uninterrupted run."""
    n = 20
    ref = tmp_path / "ref.zarr"
    collect_mod.collect(TASK, n, ref, progress=False)
    out = tmp_path / "k.zarr"
    partial = staging_path(out)
    cmd = [sys.executable, "-m", "umiable_bench.cli", "collect", "--task", TASK,
           "--episodes", str(n), "--out", str(out)]

    p = _run_until(cmd, partial, 2, signal.SIGINT)
    last = p.stderr_text.strip().splitlines()[-1].split("\r")[-1]
    saved = _committed(partial)
    assert p.returncode == 130, p.stderr_text
    assert "Traceback" not in p.stderr_text
    assert last == f"interrupted: {saved} episodes saved in {partial}; rerun the same command to resume"

    p = _run_until(cmd, partial, saved + 3, signal.SIGKILL)
    assert p.returncode == -signal.SIGKILL
    assert f"resuming {partial}: {saved} episodes saved" in p.stderr_text
    assert not out.exists() and 0 < _committed(partial) < n

    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    same_buffer(load_replay_buffer(out), load_replay_buffer(ref))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["k.zarr", "ref.zarr"]


def test_cli_collect_and_bad_arguments(tmp_path):
    out = tmp_path / "p.zarr"
    r = subprocess.run([sys.executable, "-m", "umiable_bench.cli", "collect", "--task", TASK,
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
    r = subprocess.run([sys.executable, "-m", "umiable_bench.cli", "collect", "--task", TASK,
                        "--episodes", "-3", "--out", str(out)], capture_output=True, text=True)
    assert r.returncode == 2 and "positive integer" in r.stderr


def test_a_collection_of_another_style_says_the_flags_that_resume_it(tmp_path, monkeypatch, capsys):
    """The refusal to resume with other settings names them as flags that can be pasted back."""
    from umiable_bench.tasks.perturb import DemoStyle

    def stop_at_second(env, agent, seed, **kw):
        if seed == 1:
            raise KeyboardInterrupt
        return real(env, agent, seed, **kw)

    from umiable_bench import agent as agent_mod

    real = agent_mod.run_episode
    monkeypatch.setattr(agent_mod, "run_episode", stop_at_second)
    out = tmp_path / "s.zarr"
    with pytest.raises(collect_mod.CollectionInterrupted):
        collect_mod.collect(TASK, 3, out, progress=False, style=DemoStyle("dart", pos=0.02, freq=(0.1, 0.7)))
    monkeypatch.undo()
    partial = staging_path(out)
    base = ["collect", "--task", TASK, "--episodes", "3", "--out", str(out)]
    flags = ["--style", "dart", "--style-param", "pos=0.02", "--style-param", "freq=0.1,0.7"]
    for other, given in ((["--style", "clean"], "--style clean"), ([], "--style dart"),
                         (["--style-param", "pos=0.03"], "--style dart --style-param pos=0.03")):
        assert cli.main([*base, *other]) == 1
        err = capsys.readouterr().err.strip()
        assert err == (f"umiable collect: error: {partial} holds an interrupted collection (1 episode saved) made "
                       f"with other settings: to resume it, rerun with {' '.join(flags)} in place of {given}; or "
                       f"delete {partial} to start over")
    # the flags it names resume it
    assert cli.main([*base, *flags]) == 0
    assert "resuming" in capsys.readouterr().err
    assert load_replay_buffer(out).attrs["demo_style"] == DemoStyle("dart", pos=0.02, freq=(0.1, 0.7)).to_attrs()


def test_the_same_collect_on_its_finished_store_is_done_and_another_is_refused(tmp_path, monkeypatch, capsys):
    from umiable_bench import agent as agent_mod

    out = tmp_path / "d.zarr"
    argv = ["collect", "--task", TASK, "--episodes", "2", "--out", str(out), "--style", "clean"]
    assert cli.main(argv) == 0
    capsys.readouterr()
    before = load_replay_buffer(out)

    def no_episodes(*a, **kw):
        raise AssertionError("an episode ran on a finished collection")

    monkeypatch.setattr(agent_mod, "run_episode", no_episodes)
    assert cli.main(argv) == 0  # as `umiable train` on a finished run: done, not an error
    cap = capsys.readouterr()
    assert f"already done: {out} holds this collection, complete (2 of 2 seeds successful)" in cap.err
    assert "2/2 successful demonstrations" in cap.out and "Traceback" not in cap.err
    same_buffer(load_replay_buffer(out), before)
    # another command (more seeds, another style, another first seed) is still refused, the store kept
    for other in (["--episodes", "3"], ["--style", "dart"], ["--seed", "1"]):
        i = argv.index(other[0]) if other[0] in argv else len(argv)
        assert cli.main([*argv[:i], *other, *argv[i + 2:]]) == 1
        err = capsys.readouterr().err
        assert "already holds a replay buffer of 2 episodes" in err and "--overwrite" in err
    same_buffer(load_replay_buffer(out), before)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.zarr"]
