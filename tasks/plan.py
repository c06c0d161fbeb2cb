"""A demonstration plan: piecewise minimum-jerk EE segments at human speeds, with hand jitter.

The per-task strategies (:mod:`umiable_bench.tasks.plans`) build :class:`Plan` objects and
register themselves with :func:`planner`; the scripted demonstrator
(:mod:`umiable_bench.tasks.demonstrator`) plays them. This module imports neither, so the
strategies and the demonstrator do not import each other.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from umiable_bench import geometry as geo
from umiable_bench.env import PREDICTION_HORIZON
from umiable_bench.reference import POLICY_DT

FREE_SPEED = (0.3, 0.8)  # m/s, peak speed of a free-space segment
CONTACT_SPEED = (0.06, 0.12)  # m/s, peak speed while pushing or inserting
PEAK_ANGULAR_SPEED = (1.5, 3.0)  # rad/s
MIN_SEGMENT = 0.35  # s
_MIN_JERK_PEAK = 1.875  # peak speed of a min-jerk profile is 1.875 * distance / duration


def min_jerk(tau: np.ndarray) -> np.ndarray:
    tau = np.clip(tau, 0.0, 1.0)
    return tau ** 3 * (10 - 15 * tau + 6 * tau ** 2)


@dataclass
class _Segment:
    t0: float
    duration: float
    T0: np.ndarray
    T1: np.ndarray
    w0: float
    w1: float
    path: Callable[[float], np.ndarray] | None = None  # pose at phase a in [0, 1], else T0->T1
    contact: bool = False  # in contact or about to be (a DART offset fades there)


@dataclass
class Plan:
    """A piecewise minimum-jerk EE trajectory with gripper widths, plus hand jitter."""

    T_start: np.ndarray
    width_start: float
    rng: np.random.Generator
    jitter_pos: float = 0.001
    jitter_rot: float = 0.004
    strategy: str = ""
    segments: list[_Segment] = field(default_factory=list)

    def __post_init__(self) -> None:
        # a few sinusoids per axis between 0.2 and 1.2 Hz: a slow, smooth tremor
        n = 3
        self._freq = self.rng.uniform(0.2, 1.2, (6, n))
        self._phase = self.rng.uniform(0, 2 * np.pi, (6, n))
        self._amp = self.rng.uniform(0.5, 1.0, (6, n)) / np.sqrt(n)

    @property
    def duration(self) -> float:
        s = self.segments[-1] if self.segments else None
        return s.t0 + s.duration if s else 0.0

    @property
    def end_pose(self) -> np.ndarray:
        return self.segments[-1].T1 if self.segments else self.T_start

    @property
    def end_width(self) -> float:
        return self.segments[-1].w1 if self.segments else self.width_start

    def _add(self, T1: np.ndarray, w1: float, duration: float, contact: bool = False) -> "Plan":
        self.segments.append(_Segment(self.duration, duration, self.end_pose, T1, self.end_width, w1,
                                      contact=contact))
        return self

    def move(self, p: np.ndarray, R: np.ndarray | None = None, *, contact: bool = False,
             speed: float | None = None, width: float | None = None) -> "Plan":
        """A min-jerk move to ``(p, R)`` at a random human peak speed (slower in contact)."""
        T0 = self.end_pose
        R = T0[:3, :3] if R is None else R
        dist = float(np.linalg.norm(p - T0[:3, 3]))
        angle = float(np.linalg.norm(geo.so3_log(T0[:3, :3].T @ R)))
        v = speed if speed is not None else self.rng.uniform(*(CONTACT_SPEED if contact else FREE_SPEED))
        w = self.rng.uniform(*PEAK_ANGULAR_SPEED) * (0.5 if contact else 1.0)
        dur = max(MIN_SEGMENT, _MIN_JERK_PEAK * dist / v, _MIN_JERK_PEAK * angle / w)
        return self._add(geo.make_pose(p, R), self.end_width if width is None else width, dur, contact)

    def follow(self, path: Callable[[float], np.ndarray], length: float, *, contact: bool = True,
               speed: float | None = None) -> "Plan":
        """A min-jerk traversal of a curved ``path(a)`` (a in [0, 1]) of arc ``length`` metres;
        the plan first goes to ``path(0)`` if it is not there."""
        v = speed if speed is not None else self.rng.uniform(*(CONTACT_SPEED if contact else FREE_SPEED))
        dur = max(MIN_SEGMENT, _MIN_JERK_PEAK * length / v)
        T1 = path(1.0)
        self.segments.append(_Segment(self.duration, dur, path(0.0), T1, self.end_width,
                                      self.end_width, path, contact))
        return self

    def grip(self, width: float, duration: tuple[float, float] = (0.4, 0.7)) -> "Plan":
        """Open or close the fingers with the hand still (a contact segment: it grasps or lets go)."""
        return self._add(self.end_pose, width, float(self.rng.uniform(*duration)), contact=True)

    def pause(self, duration: tuple[float, float] = (0.1, 0.4)) -> "Plan":
        return self._add(self.end_pose, self.end_width, float(self.rng.uniform(*duration)))

    def sample(self, t: float) -> tuple[np.ndarray, float]:
        """The planned tcp pose (with jitter) and gripper width at time ``t``."""
        if not self.segments or t >= self.duration:
            T, w = self.end_pose.copy(), self.end_width
        else:
            i = max(0, int(np.searchsorted([s.t0 for s in self.segments], t, side="right")) - 1)
            s = self.segments[i]
            a = float(min_jerk(np.array((t - s.t0) / s.duration)))
            T = s.path(a) if s.path is not None else geo.interpolate_pose(s.T0, s.T1, a)
            w = (1 - a) * s.w0 + a * s.w1
        n = np.sum(self._amp * np.sin(2 * np.pi * self._freq * t + self._phase), axis=1)
        T = T.copy()
        T[:3, 3] += self.jitter_pos * n[:3]
        T[:3, :3] = T[:3, :3] @ geo.so3_exp(self.jitter_rot * n[3:])
        return T, float(w)


def action_from_plan(plan: Plan, t_now: float, T_now: np.ndarray) -> np.ndarray:
    """The env action at time ``t_now``: the next 16 planned waypoints relative to ``T_now``."""
    out = np.empty((PREDICTION_HORIZON, 10))
    T_inv = geo.pose_inv(T_now)
    for k in range(PREDICTION_HORIZON):
        T, w = plan.sample(t_now + (k + 1) * POLICY_DT)
        out[k, :9] = geo.pose_to_vec9(T_inv @ T)
        out[k, 9] = w
    return out


PLANNERS: dict[str, Callable] = {}


def planner(task_name: str):
    """Register ``fn(task, model, data, T_start, width, rng) -> Plan`` for a task."""
    def deco(fn):
        PLANNERS[task_name] = fn
        return fn
    return deco
