"""Zarr replay buffer in the Diffusion Policy / UMI layout, and its reader.

On-disk layout (a zarr group)::

    <root>/                      attrs: user attrs + complete=True (+ the writer's "_writer")
        data/<key>               [T_total, ...] time-major, one array per key
        meta/episode_ends        [n_episodes] int64, cumulative end index (exclusive)
        meta/<name>              [n_episodes] optional per-episode scalars (e.g. episode_seed)

Episode ``i`` spans ``data/<key>[episode_ends[i-1]:episode_ends[i]]`` (start 0
for the first episode).

Files are written as **zarr format 2** (with zarr-python 3.x, which writes v2
cleanly via ``zarr_format=2``), so zarr-python 2.x readers such as the
original Diffusion Policy / UMI code can open them.  Arrays are chunked along
time only and use zarr's default compressor. The writer, durable and resumable, is
:mod:`umiable_bench.replay_writer`; :func:`load_replay_buffer` refuses groups without the
``complete`` flag it sets last.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zarr

__all__ = ["ReplayBuffer", "load_replay_buffer", "stored_episodes"]

_EPISODE_ENDS = "episode_ends"
_COMPLETE = "complete"
# Writer bookkeeping in the root attrs: {"episodes": committed count, "identity": the
# constructor attrs' keys}.  Rewritten atomically with every commit.
_WRITER = "_writer"


def _is_zarr_dir(path: Path) -> bool:
    return path.is_dir() and ((path / ".zgroup").exists() or (path / "zarr.json").exists())


def stored_episodes(path: str | os.PathLike[str]) -> int | None:
    """Number of episodes in the zarr replay buffer at ``path`` (``meta/episode_ends``),
    or None if it cannot be read."""
    try:
        return int(zarr.open_array(str(Path(path) / "meta" / _EPISODE_ENDS), mode="r").shape[0])
    except Exception:  # noqa: BLE001 (any unreadable store)
        return None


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
    attrs.pop(_WRITER, None)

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
