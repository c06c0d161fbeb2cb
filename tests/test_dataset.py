"""The DP dataset: samples are the env's observations and actions; fed back through ``step`` on
the Oracle they reproduce the demonstration; edge padding; the split by episode; bad input."""
import gymnasium as gym
import numpy as np
import pytest
import torch

from umiable_bench import registry
from umiable_bench.baselines.dataset import (HORIZON, OBS_KEYS, SequenceDataset, flatten_obs, obs_dim,
                                             obs_shapes)
from umiable_bench.collect import collect, relative_action
from umiable_bench.env import ACTION_HORIZON
from umiable_bench.replay_buffer import load_replay_buffer

TASK = "PegInHole"  # the shortest demonstrations


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    # clean demonstrations: their actions, replayed, reproduce the recorded trajectory (a dart
    # store's labels lead back to the plan from where the perturbed hand was, by design:
    # tests/test_perturb.py checks those)
    from umiable_bench.tasks.perturb import DemoStyle

    out = tmp_path_factory.mktemp("dp") / "peg.zarr"
    collect(TASK, 4, out, progress=False, style=DemoStyle("clean"))
    return out


@pytest.fixture(scope="module")
def data(store):
    return SequenceDataset.from_path(store, task=TASK)


def test_layout_and_shapes(data, store):
    buf = load_replay_buffer(store)
    assert len(data) == buf.n_steps and data.n_episodes == buf.n_episodes
    assert list(data.shapes) == list(OBS_KEYS) and data.shapes["keypoints"] == (4, 3)
    assert data.obs_dim == obs_dim(data.shapes) == 3 + 6 + 1 + 12
    obs, act = data.batch([0, 5])
    assert obs.shape == (2, 2, data.obs_dim) and obs.dtype == torch.float32
    assert act.shape == (2, HORIZON, 10) and act.dtype == torch.float32
    # the documented flattening: keys in OBS_KEYS order, keypoints keypoint by keypoint
    f = 5
    want = np.concatenate([buf.data["ee_pos"][f], buf.data["ee_rot6d"][f], buf.data["gripper_width"][f],
                           buf.data["keypoints"][f].reshape(-1)])
    np.testing.assert_array_equal(obs[1, 1].numpy(), want)
    item = data[f]
    assert torch.equal(item["obs"], obs[1]) and torch.equal(item["action"], act[1])


def test_samples_stack_the_previous_frame_and_repeat_the_first(data):
    for e in range(data.n_episodes):
        s = int(data.episode_starts[e])
        obs, _ = data.batch([s, s + 1, s + 7])
        assert torch.equal(obs[0, 0], obs[0, 1])  # frame 0 twice, as the env after reset
        assert torch.equal(obs[0, 1], data.obs_frames[s])
        assert torch.equal(obs[1, 0], data.obs_frames[s]) and torch.equal(obs[1, 1], data.obs_frames[s + 1])
        assert torch.equal(obs[2, 0], data.obs_frames[s + 6])
    # never reaching into the previous episode
    s1 = int(data.episode_starts[1])
    assert torch.equal(data.indices(torch.tensor([s1])), torch.tensor([[s1, s1]]))


def test_actions_are_the_relative_actions_with_the_end_repeated(data, store):
    buf = load_replay_buffer(store)
    for e in range(data.n_episodes):
        ep, s = buf.episode(e), int(data.episode_starts[e])
        n = int(data.episode_ends[e]) - s
        for i in (0, 8, n - 3, n - 1):
            np.testing.assert_array_equal(data.actions[s + i].numpy(),
                                          relative_action(ep, i).astype(np.float32))
        last = data.actions[s + n - 1].numpy()
        assert np.allclose(last, last[0])  # past the end: the last commanded pose, held


def test_dataset_actions_replayed_on_the_oracle_reproduce_the_demonstration(data, store):
    """Frame i = 8n is where the env is queried: the env's observation there is the sample's,
    and stepping the sample's action reproduces the stored tcp trajectory to well under 1 mm."""
    buf = load_replay_buffer(store)
    env = gym.make(registry.env_id(TASK, "Oracle"), record_frames=True)
    try:
        for e in range(data.n_episodes):
            ep, s = buf.episode(e), int(data.episode_starts[e])
            n = int(data.episode_ends[e]) - s
            obs, _ = env.reset(seed=int(buf.meta["episode_seed"][e]))
            i, errors, success = 0, [], False
            while True:
                o, a = data.batch([s + i])
                assert torch.allclose(flatten_obs(obs, data.shapes), o[0], atol=1e-5)
                obs, _, terminated, truncated, info = env.step(a[0].numpy())
                for k, fr in enumerate(info["frames"]):
                    j = min(i + 1 + k, n - 1)
                    errors.append(np.linalg.norm(fr["ee_pose_world"][:3, 3] - ep["ee_pose_world"][j, :3]))
                i += ACTION_HORIZON
                if terminated or truncated:
                    success = info["success"]
                    break
            assert success, f"episode {e} did not succeed when replayed from the dataset"
            assert i >= n - 1 - ACTION_HORIZON  # it took as long as the demonstration
            assert max(errors) < 1e-3, f"episode {e}: tcp off the demonstration by {max(errors) * 1e3:.3f} mm"
    finally:
        env.close()


def test_split_by_episode_is_seeded_and_disjoint(data):
    train, val = data.split(0.25, seed=0)
    assert sorted(train + val) == list(range(data.n_episodes)) and len(val) == 1
    assert data.split(0.25, seed=0) == (train, val)
    assert len({tuple(data.split(0.25, seed=s)[1]) for s in range(12)}) > 1
    frames_t, frames_v = data.episode_frames(train), data.episode_frames(val)
    assert set(data.frame_episode[frames_v].tolist()) == set(val)
    assert len(frames_t) + len(frames_v) == len(data) and not set(frames_t.tolist()) & set(frames_v.tolist())
    assert data.split(0.0, seed=0) == (list(range(data.n_episodes)), [])
    with pytest.raises(ValueError):
        data.split(1.0)


def test_normalizers_and_fingerprint(data):
    n = data.fit_normalizers()
    obs, act = data.batch(torch.arange(len(data)))
    assert n["obs"].normalize(obs).abs().max() <= 1 + 1e-5
    assert n["action"].normalize(act).abs().max() <= 1 + 1e-5
    # the held peg's keypoints barely move in the tool frame: their scale is capped by the floor
    assert n["obs"].scale[10:16].max() <= 2 / 0.05 + 1e-3
    fp = data.fingerprint()
    assert fp == data.fingerprint() and len(fp) == 16
    other = SequenceDataset(data.obs_frames.clone(), data.actions.clone(), data.episode_ends, data.shapes)
    assert other.fingerprint() == fp
    other.actions[0, 0, 0] += 1e-3
    assert other.fingerprint() != fp


def test_flatten_obs_checks_keys_and_shapes():
    shapes = obs_shapes(3)
    one = {"ee_pos": np.zeros((2, 3)), "ee_rot6d": np.zeros((2, 6)), "gripper_width": np.zeros((2, 1)),
           "keypoints": np.arange(18.0).reshape(2, 3, 3), "wrist_rgb": np.zeros((2, 8, 8, 3), np.uint8)}
    x = flatten_obs(one, shapes)
    assert x.shape == (2, 19) and torch.equal(x[1, 10:], torch.arange(9.0, 18.0))
    batch = {k: np.stack([v, v, v]) for k, v in one.items()}
    assert flatten_obs(batch, shapes).shape == (3, 2, 19)
    with pytest.raises(ValueError, match="lacks key 'keypoints'"):
        flatten_obs({k: v for k, v in one.items() if k != "keypoints"}, shapes)
    with pytest.raises(ValueError, match="'ee_pos' has shape"):
        flatten_obs({**one, "ee_pos": np.zeros((1, 3))}, shapes)
    with pytest.raises(ValueError, match="'keypoints' has shape"):
        flatten_obs({**one, "keypoints": np.zeros((2, 4, 3))}, shapes)
    with pytest.raises(ValueError, match="batch shape"):
        flatten_obs({**batch, "ee_pos": np.zeros((2, 2, 3))}, shapes)
    with pytest.raises(ValueError, match="NaN"):
        flatten_obs({**one, "ee_pos": np.full((2, 3), np.nan)}, shapes)


def test_a_store_of_another_task_is_refused(store):
    with pytest.raises(ValueError, match="holds 'PegInHole' demonstrations, not 'RotateValve'"):
        SequenceDataset.from_path(store, task="RotateValve")
    with pytest.raises(FileNotFoundError):
        SequenceDataset.from_path(store.parent / "nothing.zarr")
