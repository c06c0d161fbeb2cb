"""Demonstration styles: how the scripted demonstrator's hand departs from its own plan.

``clean`` is the demonstrator as it was first written: the hand executes the plan (with its
millimetre jitter), so every recorded state lies on the plan and a policy trained on it has
never seen the gripper away from where it meant it to be.

``dart`` (DART, Laskey et al. 2017: disturbances injected while the supervisor demonstrates)
holds recoveries, as a person's demonstrations drift and correct:

* the **commanded** tcp pose is the plan plus a smooth, seeded random offset: per axis a sum of
  three sinusoids between ``freq`` Hz (so it changes over about a second), scaled by ``pos``
  metres and ``rot`` radians (defaults: a median offset of about 1 cm, 95% under about 2 cm;
  about 3 degrees). It ramps in over the first second and fades to ``contact_level`` of
  itself within ``fade`` seconds of every contact segment (insertion, grasp, release, the push
  of the valve) and of the plan's end, where a person slows down and is precise;
* the **label** is still the plan: the store's ``action_pose_world`` is the planned pose, so
  a frame's action (``inv(T_measured) @ T_plan``) is the way back from where the hand is;
* the **approach paths vary**: each free-space straight move longer than 5 cm bows out through a
  via-point up to ``via`` metres off the straight line (never downward), drawn per move.

Both the offset and the via-points draw from their own generator (the episode's seed, another
stream), so a ``dart`` demonstration has the same strategy, timing and jitter as the ``clean``
one of its seed, and ``clean`` plans are exactly what they were.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping

import numpy as np

from umiable_bench import geometry as geo
from umiable_bench.tasks.plan import Plan, min_jerk

STYLES = ("dart", "clean")
DEFAULT_STYLE = "dart"
VIA_MIN_MOVE = 0.05  # m: shorter free moves stay straight


@dataclasses.dataclass(frozen=True)
class DemoStyle:
    """A demonstration style and its parameters (only ``dart`` has any that act).

    Every parameter is checked on construction; one out of its range is a ``ValueError``
    naming it, its value and the range."""

    name: str = DEFAULT_STYLE
    pos: float = 0.015  # m, per-axis scale of the position offset
    rot: float = 0.05  # rad, per-axis scale of the rotation offset
    freq: tuple[float, float] = (0.2, 0.8)  # Hz, the sinusoids' frequency range
    ramp_in: float = 1.5  # s, the offset grows from 0 over the episode's first seconds
    fade: float = 0.5  # s, distance in time from a contact segment over which it fades
    contact_level: float = 0.15  # fraction of the offset left during contact segments
    via: float = 0.02  # m, largest via-point offset of a free-space move

    # (low, high) of every numeric parameter, both inclusive
    RANGES = {"pos": (0.0, 0.05), "rot": (0.0, 0.2), "ramp_in": (0.0, 5.0), "fade": (0.0, 5.0),
              "contact_level": (0.0, 1.0), "via": (0.0, 0.1)}
    FREQ_RANGE = (0.01, 5.0)

    def __post_init__(self) -> None:
        if self.name not in STYLES:
            raise ValueError(f"demonstration style {self.name!r} is not one of {STYLES}")
        for k, (lo, hi) in self.RANGES.items():
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or not lo <= v <= hi:
                raise ValueError(f"demonstration style parameter {k}={v!r} is out of range: "
                                 f"expected a number in [{lo}, {hi}]")
            object.__setattr__(self, k, float(v))
        f = self.freq
        try:
            f = tuple(float(x) for x in f)
        except (TypeError, ValueError):
            f = ()
        lo, hi = self.FREQ_RANGE
        if len(f) != 2 or not all(math.isfinite(x) for x in f) or not lo <= f[0] <= f[1] <= hi:
            raise ValueError(f"demonstration style parameter freq={self.freq!r} is out of range: "
                             f"expected (low, high) Hz with {lo} <= low <= high <= {hi}")
        object.__setattr__(self, "freq", f)

    @property
    def perturbs(self) -> bool:
        return self.name == "dart"

    def to_attrs(self) -> dict[str, Any]:
        """What a store's ``demo_style`` attribute holds: the name, and the parameters that act."""
        if not self.perturbs:
            return {"name": self.name}
        d = dataclasses.asdict(self)
        d["freq"] = list(self.freq)
        return d

    @classmethod
    def from_attrs(cls, attrs: Mapping[str, Any] | None) -> "DemoStyle":
        """The style a store was made with; a store without the attribute predates styles and
        is ``clean``."""
        if not attrs:
            return cls("clean")
        fields = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in attrs.items() if k in fields})


def style_rng(seed: int) -> np.random.Generator:
    """The generator of a seed's perturbation and via-points, apart from its plan's."""
    return np.random.default_rng([seed, 7919, 2])


def _contact_intervals(plan: Plan) -> list[tuple[float, float]]:
    out = [(s.t0, s.t0 + s.duration) for s in plan.segments if s.contact]
    out.append((plan.duration, math.inf))  # the hold after the plan
    return out


def add_via_points(plan: Plan, rng: np.random.Generator, via: float) -> None:
    """Bow every free-space straight move longer than :data:`VIA_MIN_MOVE` out through a
    via-point: the path becomes ``lerp(p0, p1, a) + b sin(pi a)`` with ``b`` perpendicular to the
    move, ``|b|`` uniform in ``[0, via]``, its vertical part made upward (so never towards the
    table). The segment keeps
    its timing and end poses, so the plan stays continuous."""
    if via <= 0:
        return
    for s in plan.segments:
        if s.contact or s.path is not None:
            continue
        p0, p1 = s.T0[:3, 3], s.T1[:3, 3]
        d = p1 - p0
        L = float(np.linalg.norm(d))
        if L < VIA_MIN_MOVE:
            continue
        u = rng.normal(size=3)
        u -= d * (u @ d) / (L * L)
        n = float(np.linalg.norm(u))
        if n < 1e-9:
            continue
        b = u / n * rng.uniform(0.0, via)
        b[2] = abs(b[2])  # never bow down towards the table
        T0, T1 = s.T0.copy(), s.T1.copy()

        def path(a: float, T0=T0, T1=T1, b=b) -> np.ndarray:
            T = geo.interpolate_pose(T0, T1, a)
            T[:3, 3] += b * math.sin(math.pi * a)
            return T

        s.path = path


class PerturbedPlan:
    """A plan as the perturbed hand executes it: :meth:`sample` is the plan's pose with the
    style's offset (position in the world frame, rotation in the tcp frame); the width and
    the timing are the plan's. :attr:`plan` is the label."""

    def __init__(self, plan: Plan, style: DemoStyle, rng: np.random.Generator) -> None:
        self.plan, self.style = plan, style
        n = 3
        self._freq = rng.uniform(*style.freq, (6, n))
        self._phase = rng.uniform(0, 2 * np.pi, (6, n))
        self._amp = rng.uniform(0.5, 1.0, (6, n)) / np.sqrt(n)
        self._scale = np.r_[np.full(3, style.pos), np.full(3, style.rot)]
        self._contacts = _contact_intervals(plan)

    @property
    def duration(self) -> float:
        return self.plan.duration

    @property
    def strategy(self) -> str:
        return self.plan.strategy

    def envelope(self, t: float) -> float:
        """The offset's scale at ``t``: 0 at the start, 1 in free space, ``contact_level`` in
        and at the edge of contact segments, smooth (min-jerk ramps) in between."""
        st = self.style
        ramp = 1.0 if st.ramp_in == 0 else float(min_jerk(np.array(t / st.ramp_in)))
        level = 1.0
        for a, b in self._contacts:
            d = max(0.0, a - t, t - b)
            r = 1.0 if st.fade == 0 and d > 0 else (0.0 if d == 0 else float(min_jerk(np.array(d / st.fade))))
            level = min(level, st.contact_level + (1 - st.contact_level) * r)
        return ramp * level

    def offset(self, t: float) -> np.ndarray:
        """``(6,)``: position offset (m, world) and rotation vector (rad, tcp frame) at ``t``."""
        n = np.sum(self._amp * np.sin(2 * np.pi * self._freq * t + self._phase), axis=1)
        return self.envelope(t) * self._scale * n

    def sample(self, t: float) -> tuple[np.ndarray, float]:
        T, w = self.plan.sample(t)
        o = self.offset(t)
        T = T.copy()
        T[:3, 3] += o[:3]
        T[:3, :3] = T[:3, :3] @ geo.so3_exp(o[3:])
        return T, w
