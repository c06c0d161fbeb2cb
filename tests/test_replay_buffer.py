"""Tests for umiable_bench.replay_buffer (zarr Diffusion Policy / UMI layout)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import zarr

from umiable_bench.replay_buffer import ReplayBufferWriter, load_replay_buffer


def _episode(rng: np.random.Generator, T: int) -> dict[str, np.ndarray]:
    return {
        "obs": rng.standard_normal((T, 7)).astype(np.float32),
        "action": rng.standard_normal((T, 10)).astype(np.float32),
        "image": rng.integers(0, 255, (T, 4, 4, 3), dtype=np.uint8),
        "success": np.zeros(T, dtype=bool),
    }


def _write(path: Path, lengths: list[int], seed: int = 0, **kw) -> list[dict[str, np.ndarray]]:
    rng = np.random.default_rng(seed)
    eps = [_episode(rng, T) for T in lengths]
    with ReplayBufferWriter(path, attrs={"task": "PickCube", "seed": seed}, **kw) as w:
        for i, ep in enumerate(eps):
            w.add_episode(ep, meta={"episode_seed": 100 + i, "return": float(i) / 2})
    return eps


def _leftovers(tmp_path: Path) -> list[str]:
    return sorted(p.name for p in tmp_path.iterdir())


@pytest.mark.parametrize("max_buffer_bytes", [256 * 1024 * 1024, 1])  # single write vs flush per episode
def test_round_trip(tmp_path, max_buffer_bytes):
    out = tmp_path / "demo.zarr"
    lengths = [5, 1, 12, 7]
    eps = _write(out, lengths, max_buffer_bytes=max_buffer_bytes)
    assert _leftovers(tmp_path) == ["demo.zarr"]

    rb = load_replay_buffer(out)
    assert rb.n_episodes == 4
    assert rb.n_steps == sum(lengths)
    np.testing.assert_array_equal(rb.episode_ends, np.cumsum(lengths))
    assert rb.episode_ends.dtype == np.int64
    np.testing.assert_array_equal(rb.episode_lengths, lengths)
    assert rb.attrs == {"task": "PickCube", "seed": 0}
    np.testing.assert_array_equal(rb.meta["episode_seed"], [100, 101, 102, 103])
    np.testing.assert_allclose(rb.meta["return"], [0.0, 0.5, 1.0, 1.5])
    assert set(rb.data) == {"obs", "action", "image", "success"}
    for i, ep in enumerate(eps):
        got = rb.episode(i)
        for k, v in ep.items():
            assert got[k].dtype == v.dtype
            np.testing.assert_array_equal(got[k], v)
    np.testing.assert_array_equal(rb.episode(-1)["obs"], eps[-1]["obs"])
    with pytest.raises(IndexError):
        rb.episode(4)


def test_on_disk_layout_is_zarr_v2_and_readable_raw(tmp_path):
    out = tmp_path / "demo.zarr"
    _write(out, [3, 4])
    assert (out / ".zgroup").exists() and (out / "data" / "obs" / ".zarray").exists()
    assert json.loads((out / ".zattrs").read_text())["complete"] is True
    root = zarr.open_group(str(out), mode="r")
    assert root["data/obs"].shape == (7, 7)
    assert root["data/obs"].chunks[1:] == (7,)  # chunked along time only
    np.testing.assert_array_equal(root["meta/episode_ends"][:], [3, 7])


def test_mismatched_keys_and_shapes(tmp_path):
    rng = np.random.default_rng(0)
    out = tmp_path / "bad.zarr"
    with ReplayBufferWriter(out) as w:
        w.add_episode(_episode(rng, 3))
        ep = _episode(rng, 3)
        del ep["image"]
        with pytest.raises(ValueError, match="image"):
            w.add_episode(ep)
        ep = _episode(rng, 3)
        ep["action"] = np.zeros((3, 9), dtype=np.float32)
        with pytest.raises(ValueError, match=r"'action'.*\(3, 9\).*\(10,\)"):
            w.add_episode(ep)
        ep = _episode(rng, 3)
        ep["obs"] = ep["obs"].astype(np.float64)
        with pytest.raises(ValueError, match=r"'obs'.*float64"):
            w.add_episode(ep)
        ep = _episode(rng, 3)
        ep["obs"] = ep["obs"][:2]
        with pytest.raises(ValueError, match="different lengths"):
            w.add_episode(ep)
        with pytest.raises(ValueError, match="length 0"):
            w.add_episode({k: v[:0] for k, v in _episode(rng, 3).items()})
        with pytest.raises(ValueError, match="meta names"):
            w.add_episode(_episode(rng, 2), meta={"episode_seed": 1})
        with pytest.raises(ValueError, match="scalar"):
            w.add_episode(_episode(rng, 2), meta={"x": [1, 2]})
        w.add_episode(_episode(rng, 2))  # rejected episodes left no trace
    rb = load_replay_buffer(out)
    np.testing.assert_array_equal(rb.episode_ends, [3, 5])


def test_meta_names_must_be_consistent(tmp_path):
    rng = np.random.default_rng(0)
    with ReplayBufferWriter(tmp_path / "m.zarr") as w:
        w.add_episode(_episode(rng, 2), meta={"episode_seed": 1})
        with pytest.raises(ValueError, match="meta names"):
            w.add_episode(_episode(rng, 2), meta={"seed": 1})
        with pytest.raises(ValueError, match="episode_seed"):
            w.add_episode(_episode(rng, 2), meta={"episode_seed": "one"})
        with pytest.raises(ValueError, match="reserved"):
            w.add_episode(_episode(rng, 2), meta={"episode_seed": 2, "episode_ends": 3})


def test_exception_in_with_block_leaves_nothing(tmp_path):
    out = tmp_path / "demo.zarr"
    rng = np.random.default_rng(0)
    with pytest.raises(RuntimeError, match="boom"):
        with ReplayBufferWriter(out, max_buffer_bytes=1) as w:
            w.add_episode(_episode(rng, 4))  # flushed to the partial dir already
            assert any(".partial-" in n for n in _leftovers(tmp_path))
            raise RuntimeError("boom")
    assert _leftovers(tmp_path) == []


def test_missing_close_publishes_nothing(tmp_path):
    out = tmp_path / "demo.zarr"
    w = ReplayBufferWriter(out, max_buffer_bytes=1)
    w.add_episode(_episode(np.random.default_rng(0), 4))
    assert not out.exists()
    del w  # abandoned writer: finalizer removes its partial dir
    import gc
    gc.collect()
    assert _leftovers(tmp_path) == []


def test_existing_dataset_replaced_only_on_successful_close(tmp_path):
    out = tmp_path / "demo.zarr"
    _write(out, [2, 3], seed=1)
    first = load_replay_buffer(out)

    # A failed rewrite keeps the old dataset intact.
    with pytest.raises(KeyError):
        with ReplayBufferWriter(out, attrs={"task": "new"}) as w:
            w.add_episode(_episode(np.random.default_rng(9), 6))
            raise KeyError("fail")
    again = load_replay_buffer(out)
    assert again.attrs == first.attrs
    np.testing.assert_array_equal(again.data["obs"], first.data["obs"])

    # While a rewrite is in progress the old dataset is still what readers see.
    w = ReplayBufferWriter(out, attrs={"task": "new"}, max_buffer_bytes=1)
    w.add_episode(_episode(np.random.default_rng(9), 6))
    assert load_replay_buffer(out).attrs == first.attrs
    w.close()
    new = load_replay_buffer(out)
    assert new.attrs == {"task": "new"}
    np.testing.assert_array_equal(new.episode_ends, [6])
    assert _leftovers(tmp_path) == ["demo.zarr"]


def test_refuses_to_replace_non_zarr_path(tmp_path):
    victim = tmp_path / "important"
    victim.mkdir()
    (victim / "notes.txt").write_text("keep me")
    with pytest.raises(FileExistsError):
        ReplayBufferWriter(victim)
    assert (victim / "notes.txt").read_text() == "keep me"


def test_load_incomplete_dir_errors(tmp_path):
    out = tmp_path / "half.zarr"
    root = zarr.open_group(str(out), mode="w", zarr_format=2)
    root.create_group("data").create_array("obs", data=np.zeros((3, 2), np.float32))
    root.create_group("meta").create_array("episode_ends", data=np.array([3], np.int64))
    with pytest.raises(ValueError, match=r"half\.zarr.*complete"):
        load_replay_buffer(out)
    # With the flag but a broken layout it still fails, naming the path and the problem.
    root.attrs["complete"] = True
    assert load_replay_buffer(out).n_steps == 3
    zarr.open_group(str(out), mode="a")["meta"].create_array(
        "episode_ends", data=np.array([2], np.int64), overwrite=True)
    with pytest.raises(ValueError, match=r"half\.zarr.*data/obs"):
        load_replay_buffer(out)


def test_load_not_a_zarr_group(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="empty"):
        load_replay_buffer(tmp_path / "empty")
    with pytest.raises(FileNotFoundError):
        load_replay_buffer(tmp_path / "nope")


def test_partial_dir_of_interrupted_write_is_not_loadable(tmp_path):
    out = tmp_path / "demo.zarr"
    w = ReplayBufferWriter(out, max_buffer_bytes=1)
    w.add_episode(_episode(np.random.default_rng(0), 4))
    partial = next(p for p in tmp_path.iterdir() if ".partial-" in p.name)
    with pytest.raises(ValueError, match="complete"):
        load_replay_buffer(partial)
    w.abort()
    assert _leftovers(tmp_path) == []


def test_attrs_validation_and_numpy_values(tmp_path):
    with pytest.raises(ValueError, match="reserved"):
        ReplayBufferWriter(tmp_path / "a.zarr", attrs={"complete": False})
    with pytest.raises(ValueError, match="JSON"):
        ReplayBufferWriter(tmp_path / "a.zarr", attrs={"obj": object()})
    out = tmp_path / "b.zarr"
    with ReplayBufferWriter(out, attrs={"dt": np.float32(0.05), "dims": np.arange(3), "p": (1, 2)}) as w:
        w.add_episode({"x": np.ones((2, 1))})
    rb = load_replay_buffer(out)
    assert rb.attrs["dims"] == [0, 1, 2] and rb.attrs["p"] == [1, 2]
    assert rb.attrs["dt"] == pytest.approx(0.05)
    assert rb.meta == {}


def test_second_writer_same_output_in_process_rejected(tmp_path):
    out = tmp_path / "demo.zarr"
    w = ReplayBufferWriter(out)
    with pytest.raises(RuntimeError, match="another"):
        ReplayBufferWriter(out)
    w.abort()
    ReplayBufferWriter(out).abort()  # released after abort


def test_empty_buffer(tmp_path):
    out = tmp_path / "e.zarr"
    with ReplayBufferWriter(out):
        pass
    rb = load_replay_buffer(out)
    assert rb.n_episodes == 0 and rb.n_steps == 0 and rb.data == {}
