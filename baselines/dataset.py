"""Training data for the DP baseline, read from the zarr stores that ``umiable collect`` writes.

One sample per stored frame ``i`` of every episode (README, "The dataset store"):

- **observation** ``[n_obs_steps, D]``: frames ``i - n_obs_steps + 1 .. i`` of the env's
  observation keys, oldest first, with frames before the episode's start repeating frame 0.
  That is exactly the env's own observation at that frame (after ``reset`` the env stacks
  frame 0 twice), flattened by :func:`flatten_obs`, the same function a policy applies to
  the env's observation dict.
- **action** ``[16, 10]``: the env's relative action at frame ``i``,
  :func:`umiable_bench.collect.relative_action` (waypoint ``k`` is
  ``inv(T_meas[i]) @ T_cmd[i + 1 + k]``; frames past the episode's end repeat its last
  frame), so feeding a sample's action to ``step`` at frame ``i`` reproduces the
  demonstration.

Flattened observation layout, per frame (``D = 10 + 3 K`` for K keypoints), in
:data:`OBS_KEYS` order: ``ee_pos`` (3), ``ee_rot6d`` (6), ``gripper_width`` (1),
``keypoints`` (K x 3, keypoint by keypoint, xyz each); the frames follow one another, oldest
first, when the network flattens ``[n_obs_steps, D]`` into its condition vector.

Normalisation (:func:`fit_normalizers`): positions (``ee_pos``, keypoints, the action's
position) and gripper widths are min-max scaled to ``[-1, 1]`` with a floor on each
dimension's range (:data:`POSITION_MIN_RANGE`, :data:`WIDTH_MIN_RANGE`); rot6d is left as is.
The train/validation split is by episode, seeded (:meth:`SequenceDataset.split`).
"""
from __future__ import annotations

import hashlib
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from umiable_bench.baselines.normalizer import LinearNormalizer

__all__ = ["OBS_KEYS", "N_OBS_STEPS", "HORIZON", "ACTION_DIM", "POSITION_MIN_RANGE", "WIDTH_MIN_RANGE",
           "obs_shapes", "obs_dim", "flatten_obs", "obs_groups", "ACTION_GROUPS", "fit_normalizers",
           "SequenceDataset"]

OBS_KEYS = ("ee_pos", "ee_rot6d", "gripper_width", "keypoints")
N_OBS_STEPS = 2
HORIZON = 16
ACTION_DIM = 10
# Floors on the normalised range (max - min) of a dimension, metres. Positions: 5 cm, so a
# keypoint that moves 3 mm in the data is scaled by 40, not 700; widths: 2 cm.
POSITION_MIN_RANGE = 0.05
WIDTH_MIN_RANGE = 0.02
# What each action dimension is: position (3), rot6d (6), gripper width (1).
ACTION_GROUPS = ("position",) * 3 + ("rotation",) * 6 + ("width",)
_KEY_GROUP = {"ee_pos": "position", "ee_rot6d": "rotation", "gripper_width": "width", "keypoints": "position"}


def obs_shapes(n_keypoints: int) -> dict[str, tuple[int, ...]]:
    """The per-frame shape of each observation key, in :data:`OBS_KEYS` order."""
    return {"ee_pos": (3,), "ee_rot6d": (6,), "gripper_width": (1,), "keypoints": (int(n_keypoints), 3)}


def obs_dim(shapes: Mapping[str, Sequence[int]]) -> int:
    """``D``: the length of one flattened observation frame."""
    return sum(math.prod(s) for s in shapes.values())


def obs_groups(shapes: Mapping[str, Sequence[int]]) -> tuple[str, ...]:
    """What each of the ``D`` flattened dimensions is: position, rotation or width."""
    out: list[str] = []
    for k, s in shapes.items():
        out += [_KEY_GROUP[k]] * math.prod(s)
    return tuple(out)


def flatten_obs(obs: Mapping[str, Any], shapes: Mapping[str, Sequence[int]],
                n_obs_steps: int = N_OBS_STEPS) -> torch.Tensor:
    """An env observation dict -> float32 ``[..., n_obs_steps, D]`` (layout: module doc).

    Each key must have shape ``(*batch, n_obs_steps, *frame_shape)`` with the same batch
    dims for every key (none for one env's observation). Keys other than ``shapes``' (the
    ``rgb`` mode's ``wrist_rgb``) are ignored. A missing key, a wrong shape or a non-finite
    value is a ``ValueError`` naming the key.
    """
    if not isinstance(obs, Mapping):
        raise ValueError(f"observation must be a dict of arrays, got {type(obs).__name__}")
    parts, batch = [], None
    for k, s in shapes.items():
        if k not in obs:
            raise ValueError(f"observation lacks key {k!r} (has {sorted(obs)}; needs {list(shapes)})")
        a = torch.as_tensor(np.asarray(obs[k]) if not isinstance(obs[k], torch.Tensor) else obs[k])
        want = (n_obs_steps, *s)
        if a.ndim < len(want) or tuple(a.shape[a.ndim - len(want):]) != want:
            raise ValueError(f"observation {k!r} has shape {tuple(a.shape)}; expected (..., "
                             f"{', '.join(map(str, want))}) ({n_obs_steps} frames of {tuple(s)})")
        b = tuple(a.shape[:a.ndim - len(want)])
        if batch is None:
            batch = b
        elif b != batch:
            raise ValueError(f"observation {k!r} has batch shape {b}, other keys have {batch}")
        a = a.to(torch.float32)
        if not torch.isfinite(a).all():
            raise ValueError(f"observation {k!r} holds NaN or inf")
        parts.append(a.reshape(*b, n_obs_steps, -1))
    return torch.cat(parts, dim=-1)


def fit_normalizers(obs: torch.Tensor, action: torch.Tensor, shapes: Mapping[str, Sequence[int]], *,
                    position_min_range: float = POSITION_MIN_RANGE,
                    width_min_range: float = WIDTH_MIN_RANGE) -> dict[str, LinearNormalizer]:
    """``{"obs": ..., "action": ...}`` fitted on observation frames ``[..., D]`` and actions
    ``[..., 10]``: min-max to [-1, 1] for positions and widths (with the range floors),
    rot6d unchanged."""
    floors = {"position": position_min_range, "width": width_min_range, "rotation": 0.0}

    def fit(data: torch.Tensor, groups: Sequence[str]) -> LinearNormalizer:
        return LinearNormalizer.fit(data, identity=[i for i, g in enumerate(groups) if g == "rotation"],
                                    min_range=torch.tensor([floors[g] for g in groups], dtype=torch.float64))

    return {"obs": fit(obs, obs_groups(shapes)), "action": fit(action, ACTION_GROUPS)}


class SequenceDataset:
    """Every frame of a replay buffer as a (observation, action) sample, held in memory.

    ``obs_frames [N, D]`` (one flattened frame per stored frame), ``actions [N, 16, 10]``
    (float32, in the env's action frame), ``frame_episode [N]``; :meth:`indices` gives the
    stored frames a sample at frame ``i`` stacks (edge frames repeated), :meth:`batch`
    gathers samples. Built by :meth:`from_path` or :meth:`from_buffer`.
    """

    def __init__(self, obs_frames: torch.Tensor, actions: torch.Tensor, episode_ends: np.ndarray,
                 shapes: Mapping[str, Sequence[int]], *, task: str | None = None,
                 n_obs_steps: int = N_OBS_STEPS, meta: Mapping[str, np.ndarray] | None = None,
                 attrs: Mapping[str, Any] | None = None, path: str | Path | None = None) -> None:
        ends = np.asarray(episode_ends, dtype=np.int64)
        n = int(ends[-1]) if ends.size else 0
        if n == 0:
            raise ValueError("the dataset holds no frames")
        if obs_frames.shape[0] != n or actions.shape[0] != n:
            raise ValueError(f"{obs_frames.shape[0]} observation and {actions.shape[0]} action frames, "
                             f"episode_ends says {n}")
        self.obs_frames, self.actions = obs_frames, actions
        self.episode_ends = ends
        self.episode_starts = np.concatenate([[0], ends[:-1]]).astype(np.int64)
        self.shapes = {k: tuple(int(x) for x in s) for k, s in shapes.items()}
        self.task, self.n_obs_steps = task, int(n_obs_steps)
        self.meta = dict(meta or {})
        self.attrs = dict(attrs or {})
        self.path = None if path is None else Path(path)
        lengths = np.diff(ends, prepend=0)
        self.frame_episode = torch.from_numpy(np.repeat(np.arange(ends.size), lengths))
        self._start = torch.from_numpy(np.repeat(self.episode_starts, lengths))

    # ------------------------------------------------------------------ building
    @classmethod
    def from_path(cls, path: str | Path, *, task: str | None = None,
                  n_obs_steps: int = N_OBS_STEPS) -> "SequenceDataset":
        """Load a store written by ``umiable collect``. ``task``: refuse a store of another
        task (``ValueError`` naming both)."""
        from umiable_bench.replay_buffer import load_replay_buffer

        return cls.from_buffer(load_replay_buffer(path), task=task, n_obs_steps=n_obs_steps)

    def demo_style(self):
        """The :class:`~umiable_bench.tasks.perturb.DemoStyle` the store was collected with."""
        from umiable_bench.tasks.perturb import DemoStyle

        return DemoStyle.from_attrs(self.attrs.get("demo_style"))

    @classmethod
    def from_buffer(cls, buffer, *, task: str | None = None, n_obs_steps: int = N_OBS_STEPS) -> "SequenceDataset":
        """Build from a loaded :class:`~umiable_bench.replay_buffer.ReplayBuffer`."""
        from umiable_bench.collect import relative_action

        stored_task = buffer.attrs.get("task")
        if task is not None and stored_task != task:
            raise ValueError(f"dataset {buffer.path} holds {stored_task!r} demonstrations, not {task!r}")
        need = (*OBS_KEYS, "ee_pose_world", "action_pose_world", "action_gripper_width")
        missing = [k for k in need if k not in buffer.data]
        if missing:
            raise ValueError(f"dataset {buffer.path} lacks data/{', data/'.join(missing)} "
                             "(not a store written by umiable collect?)")
        if buffer.n_episodes == 0:
            raise ValueError(f"dataset {buffer.path} holds no episodes")
        kp = buffer.data["keypoints"]
        if kp.ndim != 3 or kp.shape[2] != 3:
            raise ValueError(f"dataset {buffer.path}: data/keypoints has shape {kp.shape}, expected (T, K, 3)")
        shapes = obs_shapes(kp.shape[1])
        # one frame at a time through the same flattening as the env's observation
        frames = flatten_obs({k: buffer.data[k][:, None] for k in OBS_KEYS}, shapes, 1)[:, 0]
        actions = np.empty((buffer.n_steps, HORIZON, ACTION_DIM), dtype=np.float32)
        start = 0
        for e in range(buffer.n_episodes):
            episode = buffer.episode(e)
            end = int(buffer.episode_ends[e])
            for i in range(end - start):
                actions[start + i] = relative_action(episode, i, HORIZON)
            start = end
        return cls(frames, torch.from_numpy(actions), buffer.episode_ends, shapes, task=stored_task,
                   n_obs_steps=n_obs_steps, meta=buffer.meta, attrs=buffer.attrs, path=buffer.path)

    # ------------------------------------------------------------------ access
    @property
    def n_episodes(self) -> int:
        return int(self.episode_ends.size)

    @property
    def obs_dim(self) -> int:
        return int(self.obs_frames.shape[1])

    def __len__(self) -> int:
        return int(self.obs_frames.shape[0])

    def indices(self, frames: torch.Tensor) -> torch.Tensor:
        """``[B]`` sample frames -> ``[B, n_obs_steps]`` stored frames of their observations
        (oldest first), clamped to the episode's first frame."""
        frames = torch.as_tensor(frames, dtype=torch.int64)
        back = torch.arange(self.n_obs_steps - 1, -1, -1)
        return torch.maximum(frames[:, None] - back[None, :], self._start[frames][:, None])

    def batch(self, frames: torch.Tensor | Sequence[int]) -> tuple[torch.Tensor, torch.Tensor]:
        """Samples at ``frames`` -> (observations ``[B, n_obs_steps, D]``, actions ``[B, 16, 10]``)."""
        frames = torch.as_tensor(frames, dtype=torch.int64)
        return self.obs_frames[self.indices(frames)], self.actions[frames]

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        obs, action = self.batch([int(i)])
        return {"obs": obs[0], "action": action[0]}

    def episode_frames(self, episodes: Sequence[int]) -> torch.Tensor:
        """All sample frames of the given episodes, in order."""
        mask = torch.isin(self.frame_episode, torch.as_tensor(list(episodes), dtype=torch.int64))
        return torch.nonzero(mask).flatten()

    def split(self, val_fraction: float = 0.1, seed: int = 0) -> tuple[list[int], list[int]]:
        """``(train episodes, validation episodes)``: a seeded random ``val_fraction`` of the
        episodes (at least one where there are two or more) for validation."""
        if not 0.0 <= val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
        n = self.n_episodes
        n_val = 0 if val_fraction == 0 or n < 2 else min(n - 1, max(1, round(val_fraction * n)))
        order = torch.randperm(n, generator=torch.Generator().manual_seed(int(seed))).tolist()
        return sorted(order[n_val:]), sorted(order[:n_val])

    def fit_normalizers(self, frames: torch.Tensor | None = None, **floors: float) -> dict[str, LinearNormalizer]:
        """:func:`fit_normalizers` on the samples at ``frames`` (default all)."""
        f = slice(None) if frames is None else torch.as_tensor(frames, dtype=torch.int64)
        return fit_normalizers(self.obs_frames[f], self.actions[f], self.shapes, **floors)

    def fingerprint(self) -> str:
        """A short hash of the samples (episode boundaries, observations, actions): a resumed
        training run checks it is reading the same data."""
        h = hashlib.sha256()
        for a in (self.episode_ends, self.obs_frames.numpy(), self.actions.numpy()):
            h.update(np.ascontiguousarray(a).tobytes())
        return h.hexdigest()[:16]
