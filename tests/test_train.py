"""DP training: schedules, EMA, the seeded batch stream, checkpoints (weights_only, export, bad
files), and resuming an interrupted or killed run to exactly the uninterrupted run's weights."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from umiable_bench import cli
from umiable_bench.baselines import train as train_mod
from umiable_bench.baselines.checkpoint import (CheckpointError, export_checkpoint, load_checkpoint, load_dp_policy,
                                                save_checkpoint)
from umiable_bench.baselines.train import EMA, EpochSampler, TrainConfig, lr_factor, train
from umiable_bench.replay_writer import ReplayBufferWriter

TASK = "PegInHole"
TINY = {"steps": 6, "batch_size": 8, "down_dims": (8, 16), "val_every": 3, "save_every": 3, "warmup_steps": 2,
        "val_fraction": 0.25, "threads": 1, "progress": False}


def _quat(rng, n):
    q = np.concatenate([np.ones((n, 1)), rng.normal(0, 0.05, (n, 3))], axis=1)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def make_store(path: Path, task: str = TASK, episodes: int = 4, seed: int = 0) -> Path:
    """A small synthetic store in ``umiable collect``'s layout (smooth random tcp paths)."""
    rng = np.random.default_rng(seed)
    attrs = {"task": task, "embodiment": "Oracle", "obs_mode": "state", "fps": 10, "seed_start": 0}
    with ReplayBufferWriter(path, attrs=attrs) as w:
        for e in range(episodes):
            T = 18 + 3 * e
            p = np.array([0.0, 0.0, 1.0]) + np.cumsum(rng.normal(0, 0.01, (T, 3)), axis=0)
            ref = p + rng.normal(0, 0.002, (T, 3))
            f32 = np.float32
            w.add_episode({
                "ee_pos": (p - p[0]).astype(f32),
                "ee_rot6d": np.tile(np.array([1, 0, 0, 0, 1, 0], f32), (T, 1)),
                "gripper_width": np.full((T, 1), 0.01, f32),
                "keypoints": rng.normal(0, 0.1, (T, 4, 3)).astype(f32),
                "ee_pose_world": np.concatenate([p, _quat(rng, T)], axis=1).astype(f32),
                "action_pose_world": np.concatenate([ref, _quat(rng, T)], axis=1).astype(f32),
                "action_gripper_width": np.full((T, 1), 0.01, f32),
                "time": (0.1 * np.arange(T, dtype=f32))[:, None],
            }, meta={"episode_seed": e})
    return path


def _config(tmp: Path, data: Path, name: str, **kw) -> TrainConfig:
    return TrainConfig(task=TASK, data=str(data), out=str(tmp / name), **{**TINY, **kw})


def _assert_same_state(a: dict, b: dict) -> None:
    assert a["step"] == b["step"]
    for key in ("model", "ema"):
        assert a[key].keys() == b[key].keys()
        for k in a[key]:
            assert torch.equal(a[key][k], b[key][k]), f"{key}.{k} differs"
    sa, sb = a["optimizer"]["state"], b["optimizer"]["state"]
    for i in sa:
        for k in sa[i]:
            assert torch.equal(sa[i][k], sb[i][k]), f"optimizer state {i}.{k} differs"
    assert a["lr_scheduler"]["last_epoch"] == b["lr_scheduler"]["last_epoch"]


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return make_store(tmp_path_factory.mktemp("store") / "peg.zarr")


@pytest.fixture(scope="module")
def reference(tmp_path_factory, store):
    """An uninterrupted tiny run: (config, summary, its last.pt)."""
    tmp = tmp_path_factory.mktemp("ref")
    cfg = _config(tmp, store, "run")
    summary = train(cfg)
    return cfg, summary, load_checkpoint(Path(cfg.out) / "last.pt")


def test_lr_warms_up_then_decays_to_zero_by_a_cosine():
    f = [lr_factor(s, 10, 110) for s in range(110)]
    assert f[0] == pytest.approx(0.1) and f[9] == pytest.approx(1.0) and f[10] == pytest.approx(1.0)
    assert f[60] == pytest.approx(0.5) and lr_factor(110, 10, 110) == pytest.approx(0.0)
    assert all(a >= b for a, b in zip(f[10:], f[11:]))
    # the warm-up is at most a tenth of the run: 500 steps at the recipes' 15k, 100 in a 1k-step run
    assert TrainConfig(task="PegInHole", data="d", out="o").warmup() == 500
    short = TrainConfig(task="PegInHole", data="d", out="o", steps=1000)
    assert short.warmup() == 100 and lr_factor(99, short.warmup(), 1000) == pytest.approx(1.0)


def test_ema_schedule_and_update():
    net = torch.nn.Linear(2, 2)
    ema = EMA(net)
    assert ema.decay(0) == pytest.approx(0.0, abs=1e-12) and ema.decay(9999) == pytest.approx(0.999, abs=1e-4)
    assert ema.decay(10**9) == 0.9999
    with torch.no_grad():
        net.weight.fill_(1.0)
    ema.update(net, 0)  # decay 0: a copy
    assert torch.equal(ema.module.weight, net.weight)
    with torch.no_grad():
        net.weight.fill_(3.0)
    ema.update(net, 1)
    d = ema.decay(1)
    assert torch.allclose(ema.module.weight, torch.full((2, 2), d * 1.0 + (1 - d) * 3.0))
    assert not any(p.requires_grad for p in ema.module.parameters())


def test_batches_are_a_pure_function_of_seed_and_step_and_cover_each_epoch():
    frames = torch.arange(100, 137)  # 37 frames, batches of 8 straddle epochs
    s = EpochSampler(frames, 8, seed=3)
    stream = torch.cat([s.batch(i) for i in range(37)])  # 296 = 8 epochs of 37
    for e in range(8):
        assert sorted(stream[37 * e:37 * (e + 1)].tolist()) == frames.tolist()
    fresh = EpochSampler(frames, 8, seed=3)
    assert torch.equal(fresh.batch(20), s.batch(20))
    assert not torch.equal(EpochSampler(frames, 8, seed=4).batch(0), s.batch(0))


def test_a_run_writes_checkpoints_that_load_with_weights_only(reference):
    cfg, summary, last = reference
    out = Path(cfg.out)
    assert {p.name for p in out.iterdir()} >= {"last.pt", "policy.pt", "history.json"}
    for name in ("last.pt", "policy.pt"):
        torch.load(out / name, weights_only=True)  # plain tensors and types only
    policy_ckpt = load_checkpoint(out / "policy.pt", task=TASK)
    assert policy_ckpt["kind"] == "policy" and "optimizer" not in policy_ckpt and "model" not in policy_ckpt
    assert (out / "policy.pt").stat().st_size < (out / "last.pt").stat().st_size
    for k, v in last["ema"].items():
        assert torch.equal(policy_ckpt["ema"][k], v)
    assert last["config"]["task"] == TASK and last["config"]["obs_shapes"]["keypoints"] == [4, 3]
    assert last["config"]["down_dims"] == [8, 16] and last["step"] == 6
    assert set(last["code_version"]) == {"package_version", "git_commit", "git_dirty"}
    assert last["dataset"]["episodes"] == 4 and len(last["dataset"]["val_episodes"]) == 1
    history = json.loads((out / "history.json").read_text())
    assert [r["step"] for r in history] == [3, 6] and history == last["history"]
    assert all(np.isfinite(r["val_loss"]) and np.isfinite(r["val_pos_err_mm"]) for r in history)
    assert summary["steps"] == 6 and summary["resumed_from"] == 0 and summary["params"] > 0
    # the shipped policy samples valid actions from an env-shaped observation
    policy = load_dp_policy(out / "policy.pt", task=TASK)
    obs = {"ee_pos": np.zeros((2, 3), np.float32), "ee_rot6d": np.tile(np.float32([1, 0, 0, 0, 1, 0]), (2, 1)),
           "gripper_width": np.full((2, 1), 0.01, np.float32), "keypoints": np.zeros((2, 4, 3), np.float32)}
    a = policy.predict_action(obs, torch.Generator().manual_seed(0))
    assert a.shape == (16, 10) and torch.isfinite(a).all()


def test_an_interrupted_run_resumes_to_the_uninterrupted_weights(tmp_path, store, reference, monkeypatch, capsys):
    cfg = _config(tmp_path, store, "run")
    real_batch = EpochSampler.batch

    def interrupt_at_4(self, step):
        if step == 4:
            os.kill(os.getpid(), signal.SIGINT)  # lands during step 4; that step finishes and is saved
        return real_batch(self, step)

    monkeypatch.setattr(EpochSampler, "batch", interrupt_at_4)
    with pytest.raises(train_mod.TrainingInterrupted) as e:
        train(cfg)
    assert e.value.step == 5 and e.value.exit_code == 130 and "rerun the same command" in str(e.value)
    assert load_checkpoint(Path(cfg.out) / "last.pt")["step"] == 5
    monkeypatch.setattr(EpochSampler, "batch", real_batch)
    s = train(cfg)
    assert s["resumed_from"] == 5
    _assert_same_state(load_checkpoint(Path(cfg.out) / "last.pt"), reference[2])
    def losses(ckpt):
        return [{k: v for k, v in r.items() if k != "elapsed_s"} for r in ckpt["history"]]

    assert losses(load_checkpoint(Path(cfg.out) / "last.pt")) == losses(reference[2])
    # rerunning a finished run changes nothing
    again = train(cfg)
    assert again["resumed_from"] == 6 and again["steps_per_s"] is None
    _assert_same_state(load_checkpoint(Path(cfg.out) / "last.pt"), reference[2])


@pytest.mark.slow
def test_a_killed_cli_run_resumes_to_the_uninterrupted_weights(tmp_path, store):
    args = ["train", "--task", TASK, "--data", str(store), "--steps", "120", "--batch-size", "4",
            "--down-dims", "8,16", "--save-every", "10", "--val-every", "60", "--threads", "1"]
    ref = tmp_path / "ref"
    assert cli.main(args + ["--out", str(ref)]) == 0
    out = tmp_path / "killed"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-m", "umiable_bench.cli", *args, "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    try:
        deadline, step = time.monotonic() + 120, 0
        while time.monotonic() < deadline and proc.poll() is None:
            if (out / "last.pt").exists():
                step = load_checkpoint(out / "last.pt")["step"]
                if step >= 10:
                    break
            time.sleep(0.02)
        proc.kill()
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    killed_at = load_checkpoint(out / "last.pt")["step"]
    assert 10 <= killed_at < 120, "the run was not killed part-way"
    assert not (out / "policy.pt").exists()
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr
    assert f"resuming at step {killed_at}" in r.stderr
    _assert_same_state(load_checkpoint(out / "last.pt"), load_checkpoint(ref / "last.pt"))


def test_resuming_with_other_settings_or_data_is_refused(tmp_path, store, reference):
    cfg, _, _ = reference
    for change, word in (({"steps": 8}, "steps"), ({"lr": 3e-4}, "lr"), ({"seed": 1}, "seed"),
                         ({"down_dims": (16, 32)}, "down_dims")):
        other = TrainConfig(**{**cfg.__dict__, **change})
        with pytest.raises(CheckpointError, match=f"other settings.*{word}"):
            train(other)
    # the device and the validation/checkpoint cadence may change on resume
    assert train(TrainConfig(**{**cfg.__dict__, "val_every": 2, "save_every": 5}))["resumed_from"] == 6
    other_data = make_store(tmp_path / "other.zarr", seed=1)
    with pytest.raises(CheckpointError, match="other data"):
        train(TrainConfig(**{**cfg.__dict__, "data": str(other_data)}))
    rotate = make_store(tmp_path / "valve.zarr", task="RotateValve")
    with pytest.raises(ValueError, match="not 'PegInHole'"):
        train(TrainConfig(**{**cfg.__dict__, "data": str(rotate)}))


def test_bad_checkpoints_are_clear_errors(tmp_path, reference):
    cfg, _, last = reference
    good = Path(cfg.out) / "last.pt"
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "none.pt")
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint at all" * 100)
    with pytest.raises(CheckpointError, match="cannot be read"):
        load_checkpoint(garbage)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        load_checkpoint(truncated)
    plain = tmp_path / "plain.pt"
    torch.save({"weights": torch.zeros(3)}, plain)
    with pytest.raises(CheckpointError, match="not a umiable-bench DP checkpoint"):
        load_checkpoint(plain)
    with pytest.raises(CheckpointError, match="trained for task 'PegInHole', not 'RotateValve'"):
        load_checkpoint(good, task="RotateValve")
    with pytest.raises(CheckpointError, match="trained for task 'PegInHole', not 'RotateValve'"):
        load_dp_policy(Path(cfg.out) / "policy.pt", task="RotateValve")
    with pytest.raises(CheckpointError, match="cannot resume training"):
        load_checkpoint(Path(cfg.out) / "policy.pt", kind="train")
    future = tmp_path / "future.pt"
    save_checkpoint(future, {**last, "format_version": 99})
    with pytest.raises(CheckpointError, match="format version 99"):
        load_checkpoint(future)
    lacking = tmp_path / "lacking.pt"
    save_checkpoint(lacking, {k: v for k, v in last.items() if k != "normalizer"})
    with pytest.raises(CheckpointError, match="lacks"):
        load_checkpoint(lacking)
    wrong = tmp_path / "wrong.pt"
    save_checkpoint(wrong, {**last, "ema": {k: v[..., :1] for k, v in last["ema"].items()}})
    with pytest.raises(CheckpointError, match="not describe a valid DP policy"):
        load_dp_policy(wrong)
    with pytest.raises(CheckpointError):
        export_checkpoint(wrong, tmp_path / "wrong_policy.pt")
    assert not (tmp_path / "wrong_policy.pt").exists()
    # a corrupt last.pt stops a resume with the same clear error
    run = tmp_path / "run"
    run.mkdir()
    (run / "last.pt").write_bytes(truncated.read_bytes())
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        train(TrainConfig(**{**cfg.__dict__, "out": str(run)}))


def test_cli_defaults_are_train_config_s_and_errors_are_one_line(tmp_path, capsys):
    args = cli.build_parser().parse_args(["train", "--task", TASK, "--out", "x"])
    cfg = TrainConfig(task=TASK, data="d", out="x")
    for name in ("steps", "batch_size", "lr", "down_dims", "device", "seed", "threads", "val_every", "save_every"):
        assert getattr(args, name) == getattr(cfg, name), name
    assert cli.main(["train", "--task", TASK, "--data", str(tmp_path / "none.zarr"), "--out", str(tmp_path / "o")]) == 1
    assert "umiable train: error:" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["train", "--task", TASK, "--out", "o", "--down-dims", "8,x"])


def test_cli_ctrl_c_saves_and_says_how_to_resume(tmp_path, store, monkeypatch, capsys):
    real_batch = EpochSampler.batch

    def interrupt_at_2(self, step):
        if step == 2:
            os.kill(os.getpid(), signal.SIGINT)
        return real_batch(self, step)

    monkeypatch.setattr(EpochSampler, "batch", interrupt_at_2)
    out = tmp_path / "run"
    args = ["train", "--task", TASK, "--data", str(store), "--out", str(out), "--steps", "6", "--batch-size", "4",
            "--down-dims", "8,16", "--threads", "1"]
    assert cli.main(args) == 130
    err = capsys.readouterr().err
    assert f"interrupted at step 3; saved {out / 'last.pt'}; rerun the same command to resume" in err
    monkeypatch.setattr(EpochSampler, "batch", real_batch)
    assert cli.main(args) == 0
    assert "resuming at step 3" in capsys.readouterr().err


def test_a_warm_restart_starts_from_the_earlier_runs_ema_with_a_fresh_schedule(tmp_path, store, reference):
    cfg, _, ref = reference
    src = Path(cfg.out) / "last.pt"
    warm = _config(tmp_path, store, "warm", init_from=str(src), steps=1)
    # no optimisation step yet: the warm run's model starts at the earlier EMA and its normaliser
    from umiable_bench.baselines.diffusion import PolicyConfig

    policy = train_mod._warm_start(str(src), PolicyConfig.from_dict(ref["config"]),
                                   {"fingerprint": ref["dataset"]["fingerprint"]})
    for k, v in policy.unet.state_dict().items():
        assert torch.equal(v, ref["ema"][k]), k
    summary = train(warm)
    out = load_checkpoint(Path(warm.out) / "last.pt")
    assert summary["resumed_from"] == 0 and out["step"] == 1 and out["train_config"]["init_from"] == str(src)
    assert out["dataset"]["init_from"]["fingerprint"] == ref["dataset"]["fingerprint"]
    assert out["lr_scheduler"]["last_epoch"] == 1  # its own schedule, not the earlier run's
    for k in ref["normalizer"]:
        for n, t in ref["normalizer"][k].items():
            assert torch.equal(out["normalizer"][k][n], t)
    # it resumes like any run; another network is refused; other data is warned about and recorded
    assert train(warm)["resumed_from"] == 1
    with pytest.raises(CheckpointError, match="policy config"):
        train(_config(tmp_path, store, "wide", init_from=str(src), down_dims=(8, 24)))
    other = make_store(tmp_path / "other.zarr", seed=1)
    with pytest.warns(UserWarning, match="validation episodes may include"):
        train(_config(tmp_path, other, "other", init_from=str(src), steps=1))
    assert load_checkpoint(tmp_path / "other" / "last.pt")["dataset"]["init_from"]["path"] == str(ref["dataset"]["path"])
