"""Tests for umiable_bench.replay_buffer (zarr Diffusion Policy / UMI layout)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import zarr

from conftest import same_buffer
from umiable_bench import replay_writer as rb_mod
from umiable_bench.replay_buffer import load_replay_buffer, stored_episodes
from umiable_bench.replay_writer import ReplayBufferWriter, ResumeMismatchError, staging_path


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


def test_round_trip(tmp_path):
    out = tmp_path / "demo.zarr"
    lengths = [5, 1, 12, 7]
    eps = _write(out, lengths)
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
        with pytest.raises(ValueError, match="scalar int, float or bool"):
            w.add_episode(_episode(rng, 2), meta={"name": "peg"})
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


def test_exception_keeps_the_finished_episodes_and_resumes(tmp_path):
    out = tmp_path / "demo.zarr"
    rng = np.random.default_rng(0)
    eps = [_episode(rng, T) for T in (4, 2, 5)]
    with pytest.raises(RuntimeError, match="boom"):
        with ReplayBufferWriter(out, attrs={"task": "t"}) as w:
            w.add_episode(eps[0], meta={"episode_seed": 0}, attrs={"done": 1})
            w.add_episode(eps[1], meta={"episode_seed": 1}, attrs={"done": 2})
            raise RuntimeError("boom")
    assert _leftovers(tmp_path) == ["demo.zarr.partial"]  # nothing published, nothing lost
    with pytest.raises(ValueError, match="complete"):
        load_replay_buffer(staging_path(out))
    with ReplayBufferWriter(out, attrs={"task": "t"}) as w:
        assert (w.resumed_episodes, w.n_episodes, w.n_steps) == (2, 2, 6)
        assert w.attrs == {"task": "t", "done": 2}
        np.testing.assert_array_equal(w.meta_values("episode_seed"), [0, 1])
        w.add_episode(eps[2], meta={"episode_seed": 2}, attrs={"done": 3})
    assert _leftovers(tmp_path) == ["demo.zarr"]
    with ReplayBufferWriter(tmp_path / "ref.zarr", attrs={"task": "t"}) as w:
        for i, ep in enumerate(eps):
            w.add_episode(ep, meta={"episode_seed": i}, attrs={"done": i + 1})
    same_buffer(load_replay_buffer(out), load_replay_buffer(tmp_path / "ref.zarr"))


class _Killed(BaseException):
    """Stands in for the process dying at one store write."""


@pytest.mark.parametrize("kill_at", range(14))
def test_kill_at_any_write_leaves_a_consistent_store(tmp_path, monkeypatch, kill_at):
    """Die at the kill_at-th store write (resize, chunk write or attrs write) of the third
    episode: the reopened store holds the first two, or all three once its commit is written,
    and finishing it gives the same buffer as an uninterrupted write."""
    rng = np.random.default_rng(1)
    eps = [_episode(rng, T) for T in (3, 6, 4, 2)]
    ref = tmp_path / "ref.zarr"
    with ReplayBufferWriter(ref, attrs={"task": "t"}) as w:
        for i, ep in enumerate(eps):
            w.add_episode(ep, meta={"episode_seed": i}, attrs={"done": i + 1})
    out = tmp_path / "demo.zarr"
    w = ReplayBufferWriter(out, attrs={"task": "t"})
    for i in range(2):
        w.add_episode(eps[i], meta={"episode_seed": i}, attrs={"done": i + 1})

    calls = {"n": 0, "killed": False}

    def dying(real):
        def f(*a, **kw):
            if calls["n"] == kill_at:
                calls["killed"] = True
                raise _Killed
            calls["n"] += 1
            return real(*a, **kw)
        return f

    with monkeypatch.context() as m:
        m.setattr(zarr.Array, "resize", dying(zarr.Array.resize))
        m.setattr(zarr.Array, "__setitem__", dying(zarr.Array.__setitem__))
        m.setattr(rb_mod.zarr.core.attributes.Attributes, "put", dying(rb_mod.zarr.core.attributes.Attributes.put))
        try:
            w.add_episode(eps[2], meta={"episode_seed": 2}, attrs={"done": 3})
        except _Killed:
            pass
        killed = calls["killed"]
    w.release()
    # a temporary file of the write that died, as zarr's LocalStore leaves it
    (staging_path(out) / "data" / "obs" / "0.deadbeef.partial").write_bytes(b"torn")

    w = ReplayBufferWriter(out, attrs={"task": "t"})
    committed = 2 if killed else 3
    assert w.n_episodes == committed and w.attrs["done"] == committed
    for i in range(committed, 4):
        w.add_episode(eps[i], meta={"episode_seed": i}, attrs={"done": i + 1})
    w.close()
    same_buffer(load_replay_buffer(out), load_replay_buffer(ref))
    assert not list(out.rglob("*.partial"))
    if kill_at == 13:
        assert not killed  # 13 writes (4 data keys, 2 meta arrays, the commit): the range covers each


def test_kill_before_the_first_commit_starts_clean(tmp_path, monkeypatch):
    out = tmp_path / "demo.zarr"
    w = ReplayBufferWriter(out, attrs={"task": "t"})
    monkeypatch.setattr(rb_mod.ReplayBufferWriter, "_commit", lambda *a: (_ for _ in ()).throw(_Killed))
    with pytest.raises(_Killed):
        w.add_episode(_episode(np.random.default_rng(0), 3), meta={"episode_seed": 0})
    monkeypatch.undo()
    w.release()
    # the arrays of the torn first episode exist; a resumed writer drops them
    assert (staging_path(out) / "data" / "obs").is_dir()
    with ReplayBufferWriter(out, attrs={"task": "t"}) as w:
        assert w.n_episodes == 0
        w.add_episode({"other": np.ones((2, 1))})
    rb = load_replay_buffer(out)
    assert set(rb.data) == {"other"} and rb.meta == {}


def test_resume_with_other_attrs_refuses(tmp_path):
    out = tmp_path / "demo.zarr"
    w = ReplayBufferWriter(out, attrs={"task": "t", "seed": 0})
    w.add_episode(_episode(np.random.default_rng(0), 3))
    w.release()
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    for attrs in ({"task": "u", "seed": 0}, {"task": "t", "seed": 1}, {"task": "t"},
                  {"task": "t", "seed": 0, "extra": 1}):
        with pytest.raises(ResumeMismatchError) as e:
            ReplayBufferWriter(out, attrs=attrs)
        assert str(staging_path(out)) in str(e.value) and "interrupted write of 1 episode made" in str(e.value)
    with pytest.raises(ResumeMismatchError, match=r"seed: stored 0, now 1"):
        ReplayBufferWriter(out, attrs={"task": "t", "seed": 1})
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before
    w = ReplayBufferWriter(out, attrs={"task": "t", "seed": 0})
    with pytest.raises(ValueError, match="identify"):
        w.update_attrs({"seed": 3})
    w.update_attrs({"progress": 1})
    w.discard()
    assert _leftovers(tmp_path) == []


def test_missing_close_publishes_nothing(tmp_path):
    out = tmp_path / "demo.zarr"
    w = ReplayBufferWriter(out)
    w.add_episode(_episode(np.random.default_rng(0), 4))
    assert not out.exists()
    del w  # abandoned writer: its lock goes, its episodes stay
    import gc
    gc.collect()
    assert _leftovers(tmp_path) == ["demo.zarr.partial"]
    with ReplayBufferWriter(out) as w:
        assert w.n_episodes == 1
    assert load_replay_buffer(out).n_episodes == 1


def test_existing_dataset_is_refused_without_overwrite(tmp_path):
    out = tmp_path / "demo.zarr"
    _write(out, [2, 3, 1, 1], seed=1)
    first = load_replay_buffer(out)
    with pytest.raises(FileExistsError, match=rf"{out}.*4 episodes.*overwrite"):
        ReplayBufferWriter(out, attrs={"task": "new"})
    assert _leftovers(tmp_path) == ["demo.zarr"]
    same_buffer(load_replay_buffer(out), first)
    assert stored_episodes(out) == 4 and stored_episodes(tmp_path / "nope") is None

    # a dataset that appears at `out` while writing is not clobbered either
    other = tmp_path / "other.zarr"
    w = ReplayBufferWriter(other)
    w.add_episode(_episode(np.random.default_rng(9), 6))
    shutil.copytree(out, other)
    with pytest.raises(FileExistsError, match="4 episodes"):
        w.close()
    assert load_replay_buffer(other).n_episodes == 4
    assert ReplayBufferWriter(other, overwrite=True).n_episodes == 1  # still resumable


def test_existing_dataset_replaced_only_on_successful_close(tmp_path):
    out = tmp_path / "demo.zarr"
    _write(out, [2, 3], seed=1)
    first = load_replay_buffer(out)

    # A failed rewrite keeps the old dataset intact.
    with pytest.raises(KeyError):
        with ReplayBufferWriter(out, attrs={"task": "new"}, overwrite=True) as w:
            w.add_episode(_episode(np.random.default_rng(9), 6))
            raise KeyError("fail")
    again = load_replay_buffer(out)
    assert again.attrs == first.attrs
    np.testing.assert_array_equal(again.data["obs"], first.data["obs"])

    # While a rewrite is in progress the old dataset is still what readers see.
    w = ReplayBufferWriter(out, attrs={"task": "new"}, overwrite=True)
    assert w.n_episodes == 1  # the failed rewrite's episode was kept and is resumed
    w.add_episode(_episode(np.random.default_rng(9), 6))
    assert load_replay_buffer(out).attrs == first.attrs
    w.close()
    new = load_replay_buffer(out)
    assert new.attrs == {"task": "new"}
    np.testing.assert_array_equal(new.episode_ends, [6, 12])
    assert _leftovers(tmp_path) == ["demo.zarr"]


def test_unwritable_folder_fails_before_anything(readonly_dir):
    out = readonly_dir / "sub" / "demo.zarr"
    with pytest.raises(OSError, match=rf"cannot write the replay buffer {out}.*writable"):
        ReplayBufferWriter(out)
    assert not out.parent.exists()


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
    w = ReplayBufferWriter(out)
    w.add_episode(_episode(np.random.default_rng(0), 4))
    assert _leftovers(tmp_path) == ["demo.zarr.partial"]
    with pytest.raises(ValueError, match="complete"):
        load_replay_buffer(staging_path(out))
    w.discard()
    assert _leftovers(tmp_path) == []


def test_attrs_validation_and_numpy_values(tmp_path):
    for key in ("complete", "_writer"):
        with pytest.raises(ValueError, match="reserved"):
            ReplayBufferWriter(tmp_path / "a.zarr", attrs={key: False})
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
    w.release()
    ReplayBufferWriter(out).discard()  # free again once released


def test_empty_buffer(tmp_path):
    out = tmp_path / "e.zarr"
    with ReplayBufferWriter(out):
        pass
    rb = load_replay_buffer(out)
    assert rb.n_episodes == 0 and rb.n_steps == 0 and rb.data == {}
