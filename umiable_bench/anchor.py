"""Where an action chunk is anchored: the pose its relative waypoints are expressed from.

An action is UMI's relative trajectory, each waypoint a pose relative to an anchor. Which pose
that is decides what the robot's tracking errors do over an episode:

- ``measured`` (the default; the paper's, UMI's and the authors' release's): the tcp pose
  measured when the chunk arrives. Whatever the robot failed to track of the last chunk is
  accepted as the new start, so a robot that lags drifts even while every action says "hold
  where you are", and its errors integrate.
- ``commanded``: the pose the previous chunk's reference commanded for this instant, so a
  chunk continues the commanded path instead of restarting from the lagging tcp; held within
  ``cap`` metres of the measured tcp position and ``rotation_cap`` radians of its rotation
  (None: rotation not capped), so a robot that cannot follow is not commanded ever further
  away. The first chunk after a reset is anchored at the measured pose.

The observation is the same under either: it is measured. ``tracking_cost`` sees the anchored
reference (:func:`reexpress_t`: the actions re-expressed relative to the measured tcp, which is
what every embodiment's cost starts from), so guidance scores the reference that will run.
"""
from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import torch

# torch and the geometry module load where they are used: the command line reads this module's
# names (its defaults and choices) without them

ANCHORS = ("measured", "commanded")
# how far the commanded anchor may sit from the measured tcp, chosen on validation seeds on the
# Oracle and LaggyOracle, never on a test embodiment (benchmarks/anchor_cap.py, docs/ANCHOR.md)
ANCHOR_CAP = 0.03  # m
ANCHOR_ROTATION_CAP = 0.1  # rad


@dataclasses.dataclass(frozen=True)
class Anchor:
    """The anchor rule: ``kind`` one of :data:`ANCHORS`; ``cap`` (m) and ``rotation_cap``
    (rad, None: rotation not capped) apply to ``commanded``."""

    kind: str = "measured"
    cap: float = ANCHOR_CAP
    rotation_cap: float | None = ANCHOR_ROTATION_CAP

    def __post_init__(self) -> None:
        if self.kind not in ANCHORS:
            raise ValueError(f"anchor {self.kind!r} is not one of {ANCHORS}")
        for name, v in (("anchor cap", self.cap), ("anchor rotation cap", self.rotation_cap)):
            if v is None and name == "anchor rotation cap":
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"{name} must be a positive finite number, got {v!r}")

    @property
    def measured(self) -> bool:
        return self.kind == "measured"

    def config(self) -> dict[str, Any]:
        """The rule as plain data, for records and the configuration hash (the measured anchor
        has no cap to name)."""
        return {"kind": "measured"} if self.measured else dataclasses.asdict(self)

    def pose(self, T_measured: np.ndarray, T_commanded: np.ndarray | None) -> np.ndarray:
        """The anchor pose: ``T_measured`` for the measured rule or without a previous chunk
        (``T_commanded`` None), else ``T_commanded`` held within the caps of ``T_measured``."""
        if self.measured or T_commanded is None:
            return T_measured
        from umiable_bench import geometry as geo
        p_m, R_m = T_measured[:3, 3], T_measured[:3, :3]
        dp = T_commanded[:3, 3] - p_m
        n = float(np.linalg.norm(dp))
        p = p_m + dp * (self.cap / n) if n > self.cap else T_commanded[:3, 3]
        R = T_commanded[:3, :3]
        if self.rotation_cap is not None:
            w = geo.so3_log(R_m.T @ R)
            angle = float(np.linalg.norm(w))
            if angle > self.rotation_cap:
                R = R_m @ geo.so3_exp(w * (self.rotation_cap / angle))
        return geo.make_pose(p, R)


def env_kwargs(config: dict[str, Any]) -> dict[str, Any]:
    """The env's keyword arguments for an :meth:`Anchor.config` (none for the measured one)."""
    if config["kind"] == "measured":
        return {}
    return {"anchor": config["kind"], "anchor_cap": config["cap"], "anchor_rotation_cap": config["rotation_cap"]}


def anchor_words(config: dict[str, Any]) -> str:
    """An anchor's :meth:`Anchor.config` in words: ``the measured tcp``, or ``the commanded
    path (held within 30 mm and 0.1 rad of the measured tcp)``."""
    if config["kind"] == "measured":
        return "the measured tcp"
    rot = f" and {config['rotation_cap']:g} rad" if config.get("rotation_cap") is not None else ""
    return f"the commanded path (held within {1000 * config['cap']:g} mm{rot} of the measured tcp)"


def anchor_offset(T_anchor: np.ndarray, T_measured: np.ndarray) -> tuple[float, float]:
    """How far the anchor sits from the measured tcp: position (m) and rotation angle (rad)."""
    from umiable_bench import geometry as geo

    dp = float(np.linalg.norm(T_anchor[:3, 3] - T_measured[:3, 3]))
    return dp, float(np.linalg.norm(geo.so3_log(T_measured[:3, :3].T @ T_anchor[:3, :3])))


def _blocks(T_delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(T_delta[:3, :3], dtype=np.float64), np.asarray(T_delta[:3, 3], dtype=np.float64)


def reexpress(actions: np.ndarray, T_delta: np.ndarray) -> np.ndarray:
    """Actions ``[..., 16, 10]`` relative to the anchor, re-expressed relative to the measured
    tcp, ``T_delta = inv(T_measured) @ T_anchor``: positions ``R p + t``, each rot6d column
    ``R c`` (Gram-Schmidt commutes with a rotation, so this is exact for any rot6d), the width
    as it is."""
    R, t = _blocks(T_delta)
    out = np.array(actions, dtype=np.float64, copy=True)
    out[..., 0:3] = actions[..., 0:3] @ R.T + t
    out[..., 3:6] = actions[..., 3:6] @ R.T
    out[..., 6:9] = actions[..., 6:9] @ R.T
    return out


def reexpress_t(actions: torch.Tensor, T_delta: np.ndarray) -> torch.Tensor:
    """:func:`reexpress` in torch, differentiable with respect to ``actions``."""
    import torch

    R, t = (torch.as_tensor(v, dtype=actions.dtype, device=actions.device) for v in _blocks(T_delta))
    return torch.cat([actions[..., 0:3] @ R.T + t, actions[..., 3:6] @ R.T, actions[..., 6:9] @ R.T,
                      actions[..., 9:]], dim=-1)


def pull_back(grad: np.ndarray, T_delta: np.ndarray) -> np.ndarray:
    """The gradient with respect to the anchored actions from the gradient with respect to the
    re-expressed ones: :func:`reexpress` is affine, so each 3-block is multiplied by ``R^T``."""
    R, _ = _blocks(T_delta)
    out = np.array(grad, dtype=np.float64, copy=True)
    for sl in (slice(0, 3), slice(3, 6), slice(6, 9)):
        out[..., sl] = grad[..., sl] @ R
    return out
