"""The replay buffer's writer (the layout: :mod:`umiable_bench.replay_buffer`), durable and
resumable. :class:`ReplayBufferWriter` appends every episode to a staging store ``<out>.partial`` as it is
added: first the episode's rows of every ``data/`` and ``meta/`` array, then one atomic
rewrite of the root attrs that records the new episode count (the commit point).  A process
killed at any moment leaves a staging store whose committed episodes are intact; rows past the
last commit are cut off when it is reopened.  Opening a writer on the same ``out`` with the
same constructor ``attrs`` resumes it; different attrs are a :class:`ResumeMismatchError`.
Only :meth:`ReplayBufferWriter.close` marks the root ``complete=True`` and renames the staging
store to ``<out>``; an existing dataset at ``<out>`` is replaced then, and only with
``overwrite=True``.
"""

from __future__ import annotations

import errno
import os
import shutil
import weakref
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import zarr

from umiable_bench.replay_buffer import _COMPLETE, _EPISODE_ENDS, _WRITER, _is_zarr_dir, stored_episodes

try:  # advisory lock: two processes must never append to the same staging store
    import fcntl
except ImportError:  # pragma: no cover (Windows)
    fcntl = None

__all__ = ["ReplayBufferWriter", "ResumeMismatchError", "staging_path"]

_ZARR_FORMAT = 2
# Target uncompressed chunk size, whether a key is a 3-float position or an image: small
# enough that appending an episode (a read-modify-write of the last chunk) stays cheap.
_TARGET_CHUNK_BYTES = 256 * 1024
_META_CHUNK = 4096  # episodes per chunk of a meta/ array
_RESERVED_ATTRS = (_COMPLETE, _WRITER)
_STAGING_SUFFIX = ".partial"
_TMP_SUFFIX = ".partial"  # zarr's LocalStore's "<name>.<uuid>.partial" files: a kill leaves them
_META_DTYPES = {"int": np.dtype(np.int64), "f": np.dtype(np.float64), "b": np.dtype(np.bool_)}


class ResumeMismatchError(ValueError):
    """The staging store of an interrupted write was made with different attrs.

    ``stored`` and ``requested`` hold the differing attrs (a missing one is ``"<unset>"``),
    ``episodes`` the committed episodes, ``path`` the staging store."""

    def __init__(self, message: str, *, path: Path | None = None, episodes: int = 0,
                 stored: dict[str, Any] | None = None, requested: dict[str, Any] | None = None) -> None:
        super().__init__(message)
        self.path, self.episodes = path, episodes
        self.stored, self.requested = stored or {}, requested or {}


def staging_path(out_path: str | os.PathLike[str]) -> Path:
    """Where a :class:`ReplayBufferWriter` for ``out_path`` keeps its unfinished store."""
    out = Path(out_path).absolute()
    return out.with_name(out.name + _STAGING_SUFFIX)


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


def _check_attrs(attrs: Any) -> dict[str, Any]:
    if not isinstance(attrs, dict):
        raise ValueError(f"attrs must be a dict, got {type(attrs).__name__}")
    for k in _RESERVED_ATTRS:
        if k in attrs:
            raise ValueError(f"attrs key {k!r} is reserved for the writer")
    return _to_jsonable(attrs, "attrs")


def _check_name(name: Any, what: str) -> None:
    # '/' would create nested groups and leading '.' collides with zarr v2 metadata files.
    if not isinstance(name, str) or not name or "/" in name or name.startswith("."):
        raise ValueError(f"invalid {what} name {name!r}: must be a non-empty str without '/' "
                         "and not starting with '.'")


def _rmtree(path: Path) -> None:
    shutil.rmtree(path, ignore_errors=True)


def _scalar_family(dtype: np.dtype) -> str:
    """Coarse dtype family so per-episode meta can't silently mix e.g. float and int."""
    if dtype.kind in "iu":
        return "int"
    if dtype.kind in "US":
        return "str"
    return dtype.kind  # 'b' bool, 'f' float, 'c' complex


def _release_lock(fd: int) -> None:
    try:
        os.close(fd)  # closing the descriptor drops the flock
    except OSError:
        pass


class ReplayBufferWriter:
    """Append episodes durably to a zarr replay buffer and publish it atomically.

    Use as a context manager::

        with ReplayBufferWriter("demo.zarr", attrs={"task": "PickCube"}) as w:
            w.add_episode({"obs": obs, "action": act}, meta={"episode_seed": 3})

    Each :meth:`add_episode` is on disk (in ``<out>.partial``) when it returns.
    On a normal exit of the ``with`` block the store is marked ``complete=True``
    and renamed to ``out_path``.  On an exception, or if the process dies, the
    staging store keeps every committed episode and a new writer with the same
    ``out_path`` and ``attrs`` resumes it (:attr:`resumed_episodes` says how
    many it found); :meth:`discard` deletes it instead.

    Raises, before anything is written: ``FileExistsError`` if ``out_path``
    holds a dataset and ``overwrite`` is false (or holds anything that is not
    a zarr group); an ``OSError`` naming the path if the staging store cannot
    be created there (read-only folder); ``RuntimeError`` if another writer,
    in any process, holds the staging store; :class:`ResumeMismatchError` if
    the staging store was made with other ``attrs``.
    """

    def __init__(
        self,
        out_path: str | os.PathLike[str],
        attrs: dict[str, Any] | None = None,
        *,
        overwrite: bool = False,
    ) -> None:
        self.out_path = Path(out_path).absolute()
        self.partial_path = staging_path(self.out_path)
        self.overwrite = bool(overwrite)
        self._identity = _check_attrs({} if attrs is None else attrs)
        self._check_out_path()
        self._closed = False
        self._lock_fd = self._acquire()
        self._finalizer = weakref.finalize(self, _release_lock, self._lock_fd)
        try:
            # The first writes (the staging store's metadata) happen here, before any
            # episode is run: an unwritable output fails now.
            self._open()
        except OSError as e:
            self._finalizer()
            raise self._unwritable(e) from None
        except BaseException:
            self._finalizer()
            raise

    # -- public API ---------------------------------------------------------

    @property
    def n_episodes(self) -> int:
        """Episodes committed so far (including those found when resuming)."""
        return len(self._episode_ends)

    @property
    def n_steps(self) -> int:
        """Total time steps committed so far."""
        return int(self._episode_ends[-1]) if self._episode_ends else 0

    @property
    def attrs(self) -> dict[str, Any]:
        """The root attrs: the constructor's plus everything committed since (a copy)."""
        return dict(self._attrs)

    def meta_values(self, name: str) -> np.ndarray:
        """The committed values of ``meta/<name>`` (empty before the first episode)."""
        if name not in self._meta_schema or not self.n_episodes:
            return np.zeros(0)
        return self._meta[name][: self.n_episodes]

    def add_episode(self, episode: dict[str, np.ndarray], meta: dict[str, Any] | None = None,
                    attrs: dict[str, Any] | None = None) -> None:
        """Append one episode, ``{key: array [T, ...]}`` with a common T >= 1, durably.

        Keys, trailing shapes and dtypes must match the first episode; ``meta``
        holds per-episode numbers or bools, with the same names for every
        episode.  ``attrs`` (root attributes, e.g. progress counters) are
        committed together with the episode: after a crash either both or
        neither are in the store.
        """
        self._check_open()
        arrays, schema = self._validate_episode(episode)
        meta_vals, meta_schema = self._validate_meta({} if meta is None else meta)
        new_attrs = self._merged_attrs(attrs)

        n, start = self.n_episodes, self.n_steps
        length = next(iter(arrays.values())).shape[0]
        if n == 0:
            self._create_arrays(schema, meta_schema)
        # Rows at explicit offsets (not append): a write torn by an error is simply
        # overwritten by the next episode.
        for k, a in arrays.items():
            self._data[k].resize((start + length, *a.shape[1:]))
            self._data[k][start:] = a
        for k, v in {**meta_vals, _EPISODE_ENDS: start + length}.items():
            self._meta[k].resize((n + 1,))
            self._meta[k][n] = v
        self._commit(new_attrs, n + 1)
        self._episode_ends.append(start + length)
        self._schema, self._meta_schema = schema, meta_schema

    def update_attrs(self, attrs: dict[str, Any]) -> None:
        """Add or replace root attributes, durably (one atomic write)."""
        self._check_open()
        self._commit(self._merged_attrs(attrs), self.n_episodes)

    def close(self) -> None:
        """Mark the store ``complete=True`` and rename it to ``out_path``."""
        if self._closed:
            return
        try:
            self._check_out_path()  # an `out` that appeared meanwhile is not clobbered either
            self._root.attrs.put({**self._attrs, _WRITER: self._bookkeeping(self.n_episodes),
                                  _COMPLETE: True})
            self._publish()
        finally:
            self.release()

    def release(self) -> None:
        """Stop writing without publishing; the staging store stays, resumable."""
        self._closed = True
        self._finalizer()

    def discard(self) -> None:
        """Delete the staging store (``out_path`` is left untouched)."""
        self.release()
        _rmtree(self.partial_path)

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
            self.release()

    # -- internals ----------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("ReplayBufferWriter is closed")

    def _check_out_path(self) -> None:
        # Never replace anything that is not a zarr dataset (a wrong out_path must not
        # rmtree unrelated data), nor a dataset without overwrite.
        out = self.out_path
        if not (out.exists() or out.is_symlink()):
            return
        if not _is_zarr_dir(out):
            raise FileExistsError(f"{out} exists and is not a zarr group; refusing to replace it")
        if not self.overwrite:
            n = stored_episodes(out)
            what = f"{n} episode{'s' * (n != 1)}" if n is not None else "an unreadable number of episodes"
            raise FileExistsError(f"{out} already holds a replay buffer of {what}; refusing to replace "
                                  "it (pass --overwrite / overwrite=True to replace it)")

    def _acquire(self) -> int:
        """Create the staging dir and lock it (a flock on the directory itself)."""
        partial = self.partial_path
        if partial.exists() and not _is_zarr_dir(partial) and any(partial.iterdir()):
            raise FileExistsError(f"{partial} exists and is not a zarr group; refusing to write there")
        try:
            partial.mkdir(parents=True, exist_ok=True)
            fd = os.open(partial, os.O_RDONLY)
        except OSError as e:
            raise self._unwritable(e) from None
        if fcntl is not None:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as e:
                os.close(fd)
                if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    raise RuntimeError(f"another writer (this or another process) is writing "
                                       f"{self.out_path} (staging store {partial})") from None
                raise
        return fd

    def _unwritable(self, e: OSError) -> OSError:
        where = next((p for p in self.partial_path.parents if p.exists()), self.partial_path.parent)
        return type(e)(e.errno, f"cannot write the replay buffer {self.out_path}: cannot write "
                                f"{self.partial_path} ({e.strerror}; is {where} writable?)")

    def _open(self) -> None:
        """Initialise the staging store, or resume it: cut off rows past the last commit."""
        partial = self.partial_path
        for p in partial.rglob(f"*{_TMP_SUFFIX}"):  # a killed store write's temporary
            if p.is_file():
                p.unlink()
        self._root = root = zarr.open_group(str(partial), mode="a", zarr_format=_ZARR_FORMAT)
        stored = dict(root.attrs)
        self._schema: dict[str, tuple[tuple[int, ...], np.dtype]] | None = None
        self._meta_schema: dict[str, str] = {}
        self._episode_ends: list[int] = []
        book = stored.get(_WRITER)
        if isinstance(book, dict) and isinstance(book.get("episodes"), int):
            self._check_identity(stored, book)
            n = book["episodes"]
            self._attrs = {k: v for k, v in stored.items() if k not in _RESERVED_ATTRS}
        else:  # new, or killed before its first commit
            n = 0
            self._attrs = dict(self._identity)
        self.resumed_episodes = n
        if n == 0:  # start clean
            for name in list(root.keys()):
                del root[name]
            root.create_group("data")
            ends = root.create_group("meta").create_array(
                _EPISODE_ENDS, shape=(0,), dtype=np.int64, chunks=(_META_CHUNK,))
            self._data, self._meta = {}, {_EPISODE_ENDS: ends}
            self._commit(self._attrs, 0)
            return

        def corrupt(msg: str) -> ValueError:
            return ValueError(f"staging store {partial} is inconsistent ({msg}); delete it to start over")

        groups = dict(root.groups())
        if "data" not in groups or "meta" not in groups:
            raise corrupt("missing data/ or meta/")
        self._data = dict(groups["data"].arrays())
        self._meta = dict(groups["meta"].arrays())
        if _EPISODE_ENDS not in self._meta or self._meta[_EPISODE_ENDS].shape[0] < n:
            raise corrupt(f"{n} episodes committed but meta/episode_ends has fewer")
        ends = self._meta[_EPISODE_ENDS][:n].astype(np.int64)
        if ends[0] < 1 or np.any(np.diff(ends) < 1):
            raise corrupt("meta/episode_ends is not strictly increasing")
        total = int(ends[-1])
        for what, arrays, rows in (("data", self._data, total), ("meta", self._meta, n)):
            for k, a in arrays.items():
                if a.shape[0] < rows:
                    raise corrupt(f"{what}/{k} has {a.shape[0]} rows, the committed episodes {rows}")
                if a.shape[0] > rows:
                    a.resize((rows, *a.shape[1:]))
        self._schema = {k: (tuple(a.shape[1:]), np.dtype(a.dtype)) for k, a in self._data.items()}
        self._meta_schema = {k: _scalar_family(np.dtype(a.dtype)) for k, a in self._meta.items()
                             if k != _EPISODE_ENDS}
        self._episode_ends = [int(e) for e in ends]
        self._commit(self._attrs, n)  # also drops a `complete` flag of a publish that was cut short

    def _check_identity(self, stored: dict[str, Any], book: dict[str, Any]) -> None:
        keys = sorted(set(book.get("identity", [])) | set(self._identity))
        old = {k: stored.get(k, "<unset>") for k in keys}
        new = {k: self._identity.get(k, "<unset>") for k in keys}
        diff = [k for k in keys if old[k] != new[k]]
        if diff:
            what = "; ".join(f"{k}: stored {old[k]!r}, now {new[k]!r}" for k in diff)
            raise ResumeMismatchError(
                f"{self.partial_path} holds an interrupted write of {book['episodes']} "
                f"episode{'s' * (book['episodes'] != 1)} made "
                f"with other settings ({what}); rerun with the stored settings to resume it, or "
                f"delete {self.partial_path} to start over", path=self.partial_path,
                episodes=book["episodes"], stored={k: old[k] for k in diff},
                requested={k: new[k] for k in diff})

    def _bookkeeping(self, n: int) -> dict[str, Any]:
        return {"episodes": int(n), "identity": sorted(self._identity)}

    def _merged_attrs(self, attrs: dict[str, Any] | None) -> dict[str, Any]:
        if attrs is None:
            return self._attrs
        new = _check_attrs(attrs)
        changed = sorted(k for k in new if k in self._identity and new[k] != self._identity[k])
        if changed:
            raise ValueError(f"attrs {changed} identify this write (given to the constructor) "
                             "and cannot change")
        return {**self._attrs, **new}

    def _commit(self, attrs: dict[str, Any], n: int) -> None:
        # One atomic file write (zarr's store writes a temporary and renames it).
        self._root.attrs.put({**attrs, _WRITER: self._bookkeeping(n)})
        self._attrs = attrs

    def _create_arrays(self, schema: dict[str, tuple[tuple[int, ...], np.dtype]],
                       meta_schema: dict[str, str]) -> None:
        data, meta = self._root["data"], self._root["meta"]
        for k in list(data.keys()):  # left by a first episode that failed half-way
            del data[k]
        for k in [k for k in meta.keys() if k != _EPISODE_ENDS]:
            del meta[k]
        self._data = {}
        for k, (shape, dtype) in schema.items():
            step_bytes = max(1, int(np.prod(shape, dtype=np.int64)) * dtype.itemsize)
            chunk_t = max(1, _TARGET_CHUNK_BYTES // step_bytes)
            self._data[k] = data.create_array(k, shape=(0, *shape), dtype=dtype, chunks=(chunk_t, *shape))
        self._meta = {_EPISODE_ENDS: self._meta[_EPISODE_ENDS]}
        for k, fam in meta_schema.items():
            self._meta[k] = meta.create_array(k, shape=(0,), dtype=_META_DTYPES[fam], chunks=(_META_CHUNK,))

    def _validate_episode(self, episode: dict[str, np.ndarray]):
        """The episode's arrays and their schema, checked against the first episode's."""
        if not isinstance(episode, dict) or not episode:
            raise ValueError("episode must be a non-empty dict of arrays")
        arrays: dict[str, np.ndarray] = {}
        for k, v in episode.items():
            _check_name(k, "data key")
            a = np.asarray(v)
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

        schema = {k: (a.shape[1:], a.dtype) for k, a in arrays.items()}
        if self._schema is None:
            return arrays, schema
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
        return arrays, self._schema

    def _validate_meta(self, meta: dict[str, Any]):
        """The episode's meta values and their families, checked against the first episode's."""
        if not isinstance(meta, dict):
            raise ValueError(f"meta must be a dict of scalars, got {type(meta).__name__}")
        out: dict[str, Any] = {}
        families: dict[str, str] = {}
        for k, v in meta.items():
            _check_name(k, "meta")
            if k == _EPISODE_ENDS:
                raise ValueError(f"meta name {_EPISODE_ENDS!r} is reserved")
            a = np.asarray(v)
            fam = _scalar_family(a.dtype)
            if a.ndim != 0 or fam not in _META_DTYPES:
                raise ValueError(f"meta[{k!r}] must be a scalar int, float or bool, got {v!r} "
                                 "(store names in attrs and their index in meta)")
            out[k] = a.item()
            families[k] = fam
        if self.n_episodes == 0:
            return out, families
        if set(families) != set(self._meta_schema):
            raise ValueError(f"episode {self.n_episodes} meta names {sorted(families)} differ from "
                             f"the first episode's {sorted(self._meta_schema)}")
        for k, fam in families.items():
            if fam != self._meta_schema[k]:
                raise ValueError(f"episode {self.n_episodes} meta[{k!r}]={out[k]!r} is {fam}, "
                                 f"but the first episode's was {self._meta_schema[k]}")
        return out, self._meta_schema

    def _publish(self) -> None:
        """Rename the staging store to out_path, replacing an existing zarr dataset."""
        partial, out = self.partial_path, self.out_path
        if not out.exists():
            os.replace(partial, out)
            return
        # POSIX cannot atomically swap two non-empty directories, so move the
        # old one aside first; readers may briefly see no dataset, never a
        # partial one.
        old = out.with_name(f"{out.name}.old-{os.getpid()}")
        _rmtree(old)
        os.replace(out, old)
        try:
            os.replace(partial, out)
        except BaseException:
            os.replace(old, out)
            raise
        _rmtree(old)
