"""Zarr replay buffer in the Diffusion Policy / UMI layout.

On-disk layout (a zarr group)::

    <root>/                      attrs: user attrs + complete=True
        data/<key>               [T_total, ...] time-major, one array per key
        meta/episode_ends        [n_episodes] int64, cumulative end index (exclusive)
        meta/<name>              [n_episodes] optional per-episode scalars (e.g. episode_seed)

Episode ``i`` spans ``data/<key>[episode_ends[i-1]:episode_ends[i]]`` (start 0
for the first episode).

Files are written as **zarr format 2** (with zarr-python 3.x, which writes v2
cleanly via ``zarr_format=2``), so zarr-python 2.x readers such as the
original Diffusion Policy / UMI code can open them.  Arrays are chunked along
time only and use zarr's default compressor (Blosc/LZ4).

Writes are crash-safe: everything goes to a sibling ``<out>.partial-<pid>``
directory, and only a successful :meth:`ReplayBufferWriter.close` marks the root
``complete=True`` and renames it to ``<out>``.  :func:`load_replay_buffer`
refuses groups without that flag.
"""

from __future__ import annotations

import os
import shutil
import weakref
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import zarr

__all__ = ["ReplayBufferWriter", "ReplayBuffer", "load_replay_buffer"]

_ZARR_FORMAT = 2
# Target uncompressed chunk size; keeps chunks ~MBs whether a key is a
# 3-float position or an image.
_TARGET_CHUNK_BYTES = 4 * 1024 * 1024
_EPISODE_ENDS = "episode_ends"
_COMPLETE = "complete"

# Partial dirs owned by live writers in this process: a second writer for the
# same output would otherwise share (and clobber) `<out>.partial-<pid>`.
_ACTIVE_PARTIALS: set[Path] = set()


def _to_jsonable(obj: Any, where: str) -> Any:
    """Convert numpy scalars/arrays and tuples to JSON types; raise on anything else."""
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            if not isinstance(k, str):
                raise ValueError(f"{where}: attribute keys must be str, got {k!r}")
            out[k] = _to_jsonable(v, f"{where}.{k}")
        return out
    if isinstance(obj, (list, tuple)):
        return [_to_jsonable(v, where) for v in obj]
    if isinstance(obj, np.ndarray):
        return _to_jsonable(obj.tolist(), where)
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise ValueError(f"{where}: value {obj!r} of type {type(obj).__name__} is not JSON-serialisable")


def _check_name(name: Any, what: str) -> None:
    # '/' would create nested groups and leading '.' collides with zarr v2 metadata files.
    if not isinstance(name, str) or not name or "/" in name or name.startswith("."):
        raise ValueError(f"invalid {what} name {name!r}: must be a non-empty str without '/' "
                         "and not starting with '.'")


def _is_zarr_dir(path: Path) -> bool:
    return path.is_dir() and ((path / ".zgroup").exists() or (path / "zarr.json").exists())


def _rmtree(path: Path) -> None:
    shutil.rmtree(path, ignore_errors=True)


def _scalar_family(dtype: np.dtype) -> str:
    """Coarse dtype family so per-episode meta can't silently mix e.g. str and int."""
    if dtype.kind in "iu":
        return "int"
    if dtype.kind in "US":
        return "str"
    return dtype.kind  # 'b' bool, 'f' float, 'c' complex


class ReplayBufferWriter:
    """Append episodes and atomically publish them as a zarr replay buffer.

    Use as a context manager::

        with ReplayBufferWriter("demo.zarr", attrs={"task": "PickCube"}) as w:
            w.add_episode({"obs": obs, "action": act}, meta={"episode_seed": 3})

    Episodes are buffered in memory and flushed to ``<out>.partial-<pid>``
    whenever the buffer exceeds ``max_buffer_bytes`` (and on close).  On a
    normal exit the root gets ``attrs`` plus ``complete=True`` and the partial
    directory is renamed to ``out_path``, replacing an existing zarr dataset
    there only at that moment.  On an exception nothing is published and the
    partial directory is deleted; a writer that is never closed publishes
    nothing either (its partial directory is removed when it is garbage
    collected or at interpreter exit).
    """

    def __init__(
        self,
        out_path: str | os.PathLike[str],
        attrs: dict[str, Any] | None = None,
        *,
        max_buffer_bytes: int = 256 * 1024 * 1024,
    ) -> None:
        self.out_path = Path(out_path).absolute()
        self._partial = self.out_path.with_name(f"{self.out_path.name}.partial-{os.getpid()}")
        attrs = {} if attrs is None else attrs
        if not isinstance(attrs, dict):
            raise ValueError(f"attrs must be a dict, got {type(attrs).__name__}")
        if _COMPLETE in attrs:
            raise ValueError(f"attrs key {_COMPLETE!r} is reserved for the writer")
        self._attrs = _to_jsonable(attrs, "attrs")
        self._check_out_path()
        if self._partial in _ACTIVE_PARTIALS:
            raise RuntimeError(f"another ReplayBufferWriter in this process is writing {self.out_path}")
        _ACTIVE_PARTIALS.add(self._partial)
        # A leftover from a crashed process that had our pid is stale: start clean.
        _rmtree(self._partial)
        self._finalizer = weakref.finalize(self, _release_partial, self._partial)

        self._max_buffer_bytes = int(max_buffer_bytes)
        self._schema: dict[str, tuple[tuple[int, ...], np.dtype]] | None = None
        self._meta_schema: dict[str, str] | None = None
        self._buffer: dict[str, list[np.ndarray]] = {}
        self._buffer_bytes = 0
        self._episode_ends: list[int] = []
        self._meta: dict[str, list[Any]] = {}
        self._n_steps = 0
        self._root: zarr.Group | None = None
        self._closed = False

    # -- public API ---------------------------------------------------------

    @property
    def n_episodes(self) -> int:
        """Episodes added so far."""
        return len(self._episode_ends)

    @property
    def n_steps(self) -> int:
        """Total time steps added so far."""
        return self._n_steps

    def add_episode(self, episode: dict[str, np.ndarray], meta: dict[str, Any] | None = None) -> None:
        """Append one episode: ``{key: array [T, ...]}`` with a common T >= 1.

        Keys, trailing shapes and dtypes must match the first episode; ``meta``
        holds per-episode scalars, with the same names for every episode.
        Arrays are copied, so the caller may reuse its buffers.
        """
        if self._closed:
            raise RuntimeError("add_episode() on a closed ReplayBufferWriter")
        arrays = self._validate_episode(episode)
        meta_vals = self._validate_meta({} if meta is None else meta)

        length = next(iter(arrays.values())).shape[0]
        for k, a in arrays.items():
            self._buffer.setdefault(k, []).append(a)
            self._buffer_bytes += a.nbytes
        for k, v in meta_vals.items():
            self._meta.setdefault(k, []).append(v)
        self._n_steps += length
        self._episode_ends.append(self._n_steps)
        if self._buffer_bytes >= self._max_buffer_bytes:
            self._flush()

    def update_attrs(self, attrs: dict[str, Any]) -> None:
        """Add or replace root attributes (written at close, with ``complete=True``)."""
        if _COMPLETE in attrs:
            raise ValueError(f"attrs key {_COMPLETE!r} is reserved for the writer")
        self._attrs.update(_to_jsonable(attrs, "attrs"))

    def close(self) -> None:
        """Write remaining data, metadata and ``complete=True``, then publish atomically."""
        if self._closed:
            return
        try:
            self._flush()
            root = self._open_root()
            meta = root.require_group("meta")
            ends = np.asarray(self._episode_ends, dtype=np.int64)
            meta.create_array(_EPISODE_ENDS, data=ends, chunks=(max(1, ends.size),))
            for name, values in self._meta.items():
                arr = np.asarray(values)
                meta.create_array(name, data=arr, chunks=(max(1, arr.size),))
            # The completion flag is written last so that a partially written
            # group can never look finished.
            root.attrs.update(self._attrs)
            root.attrs[_COMPLETE] = True
            self._root = None
            self._publish()
        except BaseException:
            self.abort()
            raise
        self._closed = True
        self._finalizer.detach()
        _ACTIVE_PARTIALS.discard(self._partial)

    def abort(self) -> None:
        """Discard everything written so far; ``out_path`` is left untouched."""
        self._closed = True
        self._root = None
        self._buffer.clear()
        self._finalizer()  # removes the partial dir and releases it (runs once)

    def __enter__(self) -> ReplayBufferWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    # -- internals ----------------------------------------------------------

    def _check_out_path(self) -> None:
        # Refuse to replace anything that is not a zarr dataset, so a wrong
        # out_path can never rmtree unrelated data.
        if self.out_path.exists() and not _is_zarr_dir(self.out_path):
            raise FileExistsError(f"{self.out_path} exists and is not a zarr group; refusing to replace it")

    def _validate_episode(self, episode: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        if not isinstance(episode, dict) or not episode:
            raise ValueError("episode must be a non-empty dict of arrays")
        arrays: dict[str, np.ndarray] = {}
        for k, v in episode.items():
            _check_name(k, "data key")
            a = np.array(v, copy=True)
            if a.dtype == object:
                raise ValueError(f"episode[{k!r}] has object dtype; only numeric, bool and "
                                 "fixed-size str arrays are supported")
            if a.ndim == 0:
                raise ValueError(f"episode[{k!r}] is a scalar; data arrays need a leading time axis")
            arrays[k] = np.ascontiguousarray(a)
        lengths = {k: a.shape[0] for k, a in arrays.items()}
        if len(set(lengths.values())) != 1:
            raise ValueError(f"episode arrays have different lengths: {lengths}")
        if next(iter(lengths.values())) < 1:
            raise ValueError("episode has length 0; episodes need at least one step")

        if self._schema is None:
            self._schema = {k: (a.shape[1:], a.dtype) for k, a in arrays.items()}
            return arrays
        missing = sorted(set(self._schema) - set(arrays))
        extra = sorted(set(arrays) - set(self._schema))
        if missing or extra:
            raise ValueError(f"episode {self.n_episodes} keys differ from the first episode: "
                             f"missing {missing}, unexpected {extra}")
        for k, a in arrays.items():
            shape, dtype = self._schema[k]
            if a.shape[1:] != shape or a.dtype != dtype:
                raise ValueError(
                    f"episode {self.n_episodes} key {k!r}: got shape {a.shape} dtype {a.dtype}, "
                    f"expected trailing shape {shape} dtype {dtype} as in the first episode")
        return arrays

    def _validate_meta(self, meta: dict[str, Any]) -> dict[str, Any]:
        if not isinstance(meta, dict):
            raise ValueError(f"meta must be a dict of scalars, got {type(meta).__name__}")
        out: dict[str, Any] = {}
        families: dict[str, str] = {}
        for k, v in meta.items():
            _check_name(k, "meta")
            if k == _EPISODE_ENDS:
                raise ValueError(f"meta name {_EPISODE_ENDS!r} is reserved")
            a = np.asarray(v)
            if a.ndim != 0 or a.dtype == object:
                raise ValueError(f"meta[{k!r}] must be a scalar (number, bool or str), got {v!r}")
            out[k] = a.item()
            families[k] = _scalar_family(a.dtype)
        if self._meta_schema is None:
            self._meta_schema = families
            return out
        if set(families) != set(self._meta_schema):
            raise ValueError(f"episode {self.n_episodes} meta names {sorted(families)} differ from "
                             f"the first episode's {sorted(self._meta_schema)}")
        for k, fam in families.items():
            if fam != self._meta_schema[k]:
                raise ValueError(f"episode {self.n_episodes} meta[{k!r}]={out[k]!r} is {fam}, "
                                 f"but the first episode's was {self._meta_schema[k]}")
        return out

    def _open_root(self) -> zarr.Group:
        if self._root is None:
            self._partial.parent.mkdir(parents=True, exist_ok=True)
            self._root = zarr.open_group(str(self._partial), mode="w", zarr_format=_ZARR_FORMAT)
            data = self._root.require_group("data")
            for k, (shape, dtype) in (self._schema or {}).items():
                step_bytes = max(1, int(np.prod(shape, dtype=np.int64)) * dtype.itemsize)
                chunk_t = max(1, _TARGET_CHUNK_BYTES // step_bytes)
                data.create_array(k, shape=(0, *shape), dtype=dtype, chunks=(chunk_t, *shape))
        return self._root

    def _flush(self) -> None:
        if not self._buffer:
            return
        data = self._open_root()["data"]
        for k, parts in self._buffer.items():
            data[k].append(np.concatenate(parts, axis=0), axis=0)
        self._buffer = {}
        self._buffer_bytes = 0

    def _publish(self) -> None:
        """Rename the partial dir to out_path, replacing an existing zarr dataset."""
        out = self.out_path
        if not out.exists():
            os.replace(self._partial, out)
            return
        self._check_out_path()
        # POSIX cannot atomically swap two non-empty directories, so move the
        # old one aside first; readers may briefly see no dataset, never a
        # partial one.
        old = out.with_name(f"{out.name}.old-{os.getpid()}")
        _rmtree(old)
        os.replace(out, old)
        try:
            os.replace(self._partial, out)
        except BaseException:
            os.replace(old, out)
            raise
        _rmtree(old)


def _release_partial(partial: Path) -> None:
    _rmtree(partial)
    _ACTIVE_PARTIALS.discard(partial)


@dataclass(frozen=True)
class ReplayBuffer:
    """An in-memory replay buffer loaded by :func:`load_replay_buffer`."""

    path: Path
    data: dict[str, np.ndarray]
    episode_ends: np.ndarray
    meta: dict[str, np.ndarray] = field(default_factory=dict)
    attrs: dict[str, Any] = field(default_factory=dict)

    @property
    def n_episodes(self) -> int:
        """Number of episodes."""
        return int(self.episode_ends.shape[0])

    @property
    def n_steps(self) -> int:
        """Total number of time steps over all episodes."""
        return int(self.episode_ends[-1]) if self.n_episodes else 0

    @property
    def episode_starts(self) -> np.ndarray:
        """Start index of each episode (int64)."""
        return np.concatenate([[0], self.episode_ends[:-1]]).astype(np.int64)

    @property
    def episode_lengths(self) -> np.ndarray:
        """Number of steps of each episode (int64)."""
        return np.diff(self.episode_ends, prepend=0).astype(np.int64)

    def episode(self, i: int) -> dict[str, np.ndarray]:
        """Arrays of episode ``i`` (negative indices allowed); views into :attr:`data`."""
        n = self.n_episodes
        if not -n <= i < n:
            raise IndexError(f"episode index {i} out of range for {n} episodes")
        i %= n
        start = int(self.episode_ends[i - 1]) if i > 0 else 0
        end = int(self.episode_ends[i])
        return {k: v[start:end] for k, v in self.data.items()}


def load_replay_buffer(path: str | os.PathLike[str]) -> ReplayBuffer:
    """Load a complete replay buffer written by :class:`ReplayBufferWriter` into memory.

    Raises ``FileNotFoundError`` if ``path`` does not exist and ``ValueError``
    (naming the path) if it is not a zarr group, lacks ``complete=True`` or
    violates the layout.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"replay buffer {path} does not exist")

    def bad(msg: str) -> ValueError:
        return ValueError(f"replay buffer {path}: {msg}")

    try:
        root = zarr.open_group(str(path), mode="r")
    except (zarr.errors.BaseZarrError, FileNotFoundError) as e:
        raise bad(f"not a zarr group ({e})") from e
    attrs = dict(root.attrs)
    if attrs.get(_COMPLETE) is not True:
        raise bad("group is not marked complete=True (incomplete or interrupted write?)")
    attrs.pop(_COMPLETE)

    groups = dict(root.groups())
    if "data" not in groups or "meta" not in groups:
        raise bad(f"expected groups 'data' and 'meta', found {sorted(groups)}")
    meta_arrays = {k: a[...] for k, a in groups["meta"].arrays()}
    if _EPISODE_ENDS not in meta_arrays:
        raise bad("missing meta/episode_ends")
    ends = meta_arrays.pop(_EPISODE_ENDS)
    if ends.ndim != 1 or ends.dtype.kind not in "iu":
        raise bad(f"meta/episode_ends must be a 1-D integer array, got shape {ends.shape} dtype {ends.dtype}")
    ends = ends.astype(np.int64)
    if ends.size and (ends[0] < 1 or np.any(np.diff(ends) < 1)):
        raise bad("meta/episode_ends must be strictly increasing and start >= 1")
    n_steps = int(ends[-1]) if ends.size else 0

    data = {k: a[...] for k, a in groups["data"].arrays()}
    for k, a in data.items():
        if a.ndim < 1 or a.shape[0] != n_steps:
            raise bad(f"data/{k} has shape {a.shape}, expected leading length {n_steps} "
                      "(= meta/episode_ends[-1])")
    for k, a in meta_arrays.items():
        if a.shape != ends.shape:
            raise bad(f"meta/{k} has shape {a.shape}, expected ({ends.size},) (one per episode)")
    return ReplayBuffer(path=path, data=data, episode_ends=ends, meta=meta_arrays, attrs=attrs)
