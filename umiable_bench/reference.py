"""The EE reference trajectory an embodiment's controller tracks during one env step.

A policy action is ``H`` waypoints at 10 Hz, each the pose relative to the EE pose at the
time of the call. :class:`Reference` turns it into world-frame poses at
``t_k = (k + 1) * dt`` (k = 0..H-1) with the measured pose as the anchor at ``t = 0``, and
interpolates between them: linear in position and gripper width, slerp in rotation.
Past the last waypoint it holds the last pose.
"""
from __future__ import annotations

import functools

import numpy as np

from umiable_bench import geometry as geo

POLICY_DT = 0.1
CONTROL_DT = 0.02


class Reference:
    """World-frame EE reference: anchor pose at t=0 then ``H`` waypoints every ``dt``."""

    def __init__(self, T_anchor: np.ndarray, T_waypoints: np.ndarray, width_anchor: float,
                 widths: np.ndarray, dt: float = POLICY_DT) -> None:
        poses = np.concatenate([T_anchor[None], T_waypoints], axis=0)
        self.dt = float(dt)
        self.times = np.arange(poses.shape[0]) * self.dt
        self.positions = poses[:, :3, 3].copy()
        self.rotations = poses[:, :3, :3].copy()
        q = geo.mat_to_quat(self.rotations)
        _same_hemisphere(q, 1)
        self.quats = q
        self.widths = np.concatenate([[width_anchor], np.asarray(widths, dtype=float)])
        # Controllers query the 50 Hz grid many times per step: sample it once, vectorised.
        n_grid = int(round(self.duration / CONTROL_DT)) + 1
        self.grid_times = np.arange(n_grid) * CONTROL_DT
        self.grid_positions, self.grid_quats, self.grid_widths = self._interpolate(self.grid_times)
        self.grid_rotations = geo.quat_to_mat(self.grid_quats)

    @classmethod
    def from_action(cls, T_now: np.ndarray, action: np.ndarray, width_now: float,
                    dt: float = POLICY_DT) -> "Reference":
        """Build from a validated ``(H, 10)`` action relative to ``T_now``."""
        T_rel = geo.vec9_to_pose(action[:, :9])
        T_world = T_now[None] @ T_rel
        return cls(T_now, T_world, width_now, action[:, 9], dt)

    @property
    def horizon(self) -> int:
        return len(self.times) - 1

    @property
    def duration(self) -> float:
        return float(self.times[-1])

    def _locate(self, t: np.ndarray):
        t = np.clip(np.asarray(t, dtype=float), 0.0, self.duration)
        i = np.minimum((t / self.dt).astype(int), self.horizon - 1)
        s = (t - self.times[i]) / self.dt
        return i, np.clip(s, 0.0, 1.0)

    def _interpolate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Positions, quaternions and widths at times ``t`` (1-D)."""
        i, s = self._locate(t)
        p = (1 - s)[:, None] * self.positions[i] + s[:, None] * self.positions[i + 1]
        q = geo.slerp_quat(self.quats[i], self.quats[i + 1], s)
        w = (1 - s) * self.widths[i] + s * self.widths[i + 1]
        return p, q, w

    def sample(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Positions ``(n, 3)``, rotations ``(n, 3, 3)`` and widths ``(n,)`` at times ``t``
        (times on the 50 Hz grid, the controllers' knots, are read from the cached grid)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        k = np.rint(t / CONTROL_DT)
        if np.all(np.abs(k * CONTROL_DT - t) < 1e-9):
            k = np.clip(k.astype(int), 0, len(self.grid_times) - 1)
            return self.grid_positions[k], self.grid_rotations[k], self.grid_widths[k]
        p, q, w = self._interpolate(t)
        return p, geo.quat_to_mat(q), w

    def knots(self, t: float, spacing: float, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Positions ``(n, 3)`` and rotations ``(n, 3, 3)`` at ``t + spacing * (1..n)``: what
        :meth:`sample` gives for those times, read straight from the 50 Hz grid where ``t``
        and ``spacing`` are on it (an MPC's knots at every tick)."""
        g = self.grid_knots(t, spacing)
        if g is None:
            p, R, _ = self.sample(t + spacing * np.arange(1, n + 1))
            return p, R
        k0, m = g
        k = np.minimum(k0 + m * np.arange(1, n + 1), len(self.grid_times) - 1)
        return self.grid_positions[k], self.grid_rotations[k]

    def grid_knots(self, t: float, spacing: float) -> tuple[int, int] | None:
        """``(k0, m)`` where ``t`` and ``spacing`` are on the 50 Hz grid: knot ``j`` (1..n) of
        :meth:`knots` is grid point ``min(k0 + m j, last)``; None elsewhere."""
        k0, step = self.grid_index(t), spacing / CONTROL_DT
        m = int(round(step))
        if k0 is None or t < 0 or abs(m - step) > 1e-9 or m < 1:
            return None
        return k0, m

    @functools.cached_property
    def grid_finite(self) -> bool:
        """Whether every grid position and rotation is finite."""
        return bool(np.isfinite(self.grid_positions).all() and np.isfinite(self.grid_rotations).all())

    def grid_index(self, t: float) -> int | None:
        """Index of ``t`` on the 50 Hz grid, or None if ``t`` is off it."""
        k = int(round(t / CONTROL_DT))
        if abs(k * CONTROL_DT - t) < 1e-9:
            return min(max(k, 0), len(self.grid_times) - 1)
        return None

    def pose_at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        k = self.grid_index(t)
        if k is not None:
            return self.grid_positions[k], self.grid_rotations[k]
        p, R, _ = self.sample(t)
        return p[0], R[0]

    def quat_at(self, t: float) -> np.ndarray:
        k = self.grid_index(t)
        if k is not None:
            return self.grid_quats[k]
        return geo.mat_to_quat(self.pose_at(t)[1])

    def width_at(self, t: float) -> float:
        k = self.grid_index(t)
        if k is not None:
            return float(self.grid_widths[k])
        return float(self._interpolate(np.array([float(t)]))[2][0])


def _same_hemisphere(q: np.ndarray, start: int) -> None:
    """Flip quaternions ``q[start:]`` in place, each into the hemisphere of the one before
    it, so slerp between consecutive ones takes the short way."""
    for i in range(start, len(q)):
        if np.dot(q[i], q[i - 1]) < 0:
            q[i] = -q[i]
