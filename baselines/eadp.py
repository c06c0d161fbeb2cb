"""EADP: embodiment-aware diffusion guidance (paper Eq. 13-14, Algorithm 1).

Before every DDIM step the normalised sample ``a_k [B, 16, 10]`` is nudged along the
gradient of the embodiment's tracking cost from the current state::

    a_k <- a_k - guidance_scale * alpha_bar_k * grad_{a_k} (cost_scale * L_track(env_action(unnormalize(a_k))))

``L_track`` is ``env.unwrapped.tracking_cost`` (the embodiment's controller rolled over the
candidate from the measured state, ``gradient="exact"`` through the controller's solution or
``"frozen"`` as the authors' release); the gradient flows back through
:func:`env_action` (the env's own reading of an action, see below) and the un-normalisation
into the normalised sample. The gripper width is never guided (its gradient is zero by
construction, so ``a_k[..., 9]`` leaves each guidance step bit for bit as it came).
``guidance_scale = 0`` skips the guidance, so the sample is exactly DP's.

Two modes (:data:`GUIDANCE_MODES`):

- ``"sample"``: Algorithm 1 as written, on the noisy sample ``a_k`` before the network sees it;
- ``"x0"``: the clean-sample variant: the step's predicted clean sample
  ``x0 = (a_k - sqrt(1 - alpha_bar) eps) / sqrt(alpha_bar)`` is nudged the same way and the
  DDIM update starts from it. The cost is then evaluated on a trajectory that looks like an
  action (not on noise), which degrades gracefully where Algorithm 1 diverges.

The cost scale (:data:`COST_SCALE`): the paper's guidance scales (an ablation over 0-2,
1.5 used) are tied to the paper's cost units, which ours do not share. Measured here
(``benchmarks/guidance_scale.py``) the gradient of ``L_track`` with respect to the
normalised sample has a per-sample norm of (median over DP samples and DDIM steps, PegInHole,
a checkpoint trained 15k steps):

========  ===========  =============================
robot     |grad L|     stable range of lambda, scale 1
========  ===========  =============================
UR10e     see table    see table
UAM       see table    see table
UAMDist.  see table    see table
========  ===========  =============================

so each embodiment's ``L_track`` is multiplied by a constant ``cost_scale`` chosen so that
the paper's lambda grid lands in the stable range: lambda = 1.5 sits where the mean tracking
cost of Algorithm 1's samples is lowest, and lambda = 2 still lowers it. The scale is a
property of the embodiment's cost (weights, horizon, units), not of the task; an embodiment
of one's own can declare ``guidance_cost_scale`` as a class attribute, else it gets 1.

Bad input: before ``tracking_cost`` sees a candidate it is made into what the env would
read: positions clamped to the action space's +-``POSITION_BOUND`` (zero gradient beyond),
rot6d orthonormalised by a differentiable Gram-Schmidt (a degenerate pair becomes the
identity, with no gradient), widths clamped and detached. A sample whose cost or gradient
is not finite, or whose embodiment's ``tracking_cost`` raises ``ValueError`` or
``RuntimeError``, is left unguided at that step; each such skip is counted in
:class:`GuidanceStats` (and warned about once per guidance object), never turned into a NaN.
"""
from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Callable, Sequence
from typing import Any

import torch

__all__ = ["GUIDANCE_MODES", "COST_SCALE", "cost_scale_for", "env_action", "GuidanceStats",
           "TrackingGuidance"]

GUIDANCE_MODES = ("sample", "x0")
# L_track multipliers per embodiment (module doc: how they were chosen)
COST_SCALE: dict[str, float] = {
    "Oracle": 1.0,  # L_track = 0: nothing to scale
    "UR10e": 1.0,
    "UAM": 1.0,
    "UAMDisturbed": 1.0,
}
_DEGENERATE = 1e-6


def cost_scale_for(embodiment: Any) -> float:
    """The ``L_track`` multiplier of an embodiment (instance or class): its own
    ``guidance_cost_scale`` if it declares one, else :data:`COST_SCALE` by name, else 1."""
    own = getattr(embodiment, "guidance_cost_scale", None)
    if own is not None:
        return float(own)
    return float(COST_SCALE.get(getattr(embodiment, "name", ""), 1.0))


def env_action(a: torch.Tensor) -> torch.Tensor:
    """Un-normalised candidates ``[..., 16, 10]`` -> the action the env would read, differentiably.

    Positions clamped to +-``POSITION_BOUND`` (what ``tracking_cost`` accepts; no gradient
    past the bound), rot6d orthonormalised by Gram-Schmidt (a zero or near-parallel pair of
    columns becomes the identity's, without gradient), widths clamped to ``[0, MAX_WIDTH]``
    and detached: the width is not guided.
    """
    from umiable_bench.env import MAX_WIDTH, POSITION_BOUND

    p = a[..., :3].clamp(-POSITION_BOUND, POSITION_BOUND)
    c0_raw, b = a[..., 3:6], a[..., 6:9]
    na = c0_raw.norm(dim=-1, keepdim=True)
    c0 = c0_raw / na.clamp_min(_DEGENERATE)
    b = b - (c0 * b).sum(-1, keepdim=True) * c0
    nb = b.norm(dim=-1, keepdim=True)
    c1 = b / nb.clamp_min(_DEGENERATE)
    # |b_perp| / |b| is the sine of the angle between the columns: the env rejects < 1e-3
    nb_raw = a[..., 6:9].norm(dim=-1, keepdim=True)
    bad = (na < 1e-3) | (nb < 1e-3 * nb_raw.clamp_min(_DEGENERATE)) | (nb_raw < 1e-3) | \
        ~torch.isfinite(a[..., 3:9]).all(-1, keepdim=True)
    eye = torch.tensor([1.0, 0, 0, 0, 1.0, 0], dtype=a.dtype, device=a.device)
    rot = torch.where(bad, eye, torch.cat([c0, c1], dim=-1))
    w = a[..., 9:].detach().clamp(0.0, MAX_WIDTH)
    return torch.cat([p, rot, w], dim=-1)


@dataclasses.dataclass
class GuidanceStats:
    """Counters of one guidance object (per sample and guidance step).

    ``steps``: sample-steps guided; ``skipped_nonfinite``: left unguided because the cost or
    its gradient was NaN or inf; ``skipped_error``: because ``tracking_cost`` raised;
    ``cost_calls``: ``tracking_cost`` evaluations; ``last_error``: the last message.
    """

    steps: int = 0
    skipped_nonfinite: int = 0
    skipped_error: int = 0
    cost_calls: int = 0
    last_error: str = ""

    @property
    def skipped(self) -> int:
        return self.skipped_nonfinite + self.skipped_error

    def as_dict(self) -> dict[str, Any]:
        return {"guidance_steps": self.steps, "guidance_skipped_nonfinite": self.skipped_nonfinite,
                "guidance_skipped_error": self.skipped_error, "guidance_cost_calls": self.cost_calls}

    def add(self, other: "GuidanceStats") -> None:
        self.steps += other.steps
        self.skipped_nonfinite += other.skipped_nonfinite
        self.skipped_error += other.skipped_error
        self.cost_calls += other.cost_calls
        self.last_error = other.last_error or self.last_error


class TrackingGuidance:
    """The guidance hook of :meth:`DiffusionPolicy.sample` for a batch of envs.

    ``envs[i]`` owns rows ``[i * rows_per_env, (i + 1) * rows_per_env)`` of the sample (one
    row per env for a batch of envs; ``rows_per_env = n`` for ``n`` samples from one
    observation). Each env's rows are costed by its own ``tracking_cost`` from its current
    state, scaled by its embodiment's ``cost_scale`` (or ``cost_scale`` given here), and
    the costs summed: rows do not interact, so each row's gradient is its own env's.

    Call it as ``guidance`` (mode ``"sample"``) or ``x0_guidance`` (mode ``"x0"``); which
    one :meth:`hooks` says. ``env_stats`` holds each env's counters, ``stats`` their sum;
    with ``record``, ``trace`` gets one dict per guidance step (``k``, ``alpha_bar``, the
    scaled cost and the gradient's norm per row).
    """

    def __init__(self, envs: Sequence[Any], *, guidance_scale: float, gradient: str = "exact",
                 mode: str = "sample", rows_per_env: int = 1, cost_scale: float | None = None,
                 record: bool = False) -> None:
        from umiable_bench.embodiment import check_gradient_mode

        check_gradient_mode(gradient)
        if mode not in GUIDANCE_MODES:
            raise ValueError(f"guidance mode {mode!r} is not one of {GUIDANCE_MODES}")
        if not (isinstance(guidance_scale, (int, float)) and math.isfinite(guidance_scale) and guidance_scale >= 0):
            raise ValueError(f"guidance_scale must be a finite number >= 0, got {guidance_scale!r}")
        if not isinstance(rows_per_env, int) or rows_per_env < 1:
            raise ValueError(f"rows_per_env must be a positive int, got {rows_per_env!r}")
        if not envs:
            raise ValueError("guidance needs at least one env")
        self.envs = [e.unwrapped for e in envs]
        self.guidance_scale, self.gradient, self.mode = float(guidance_scale), gradient, mode
        self.rows_per_env = rows_per_env
        self.cost_scales = [float(cost_scale) if cost_scale is not None else cost_scale_for(e.embodiment)
                            for e in self.envs]
        self.record = record
        self.env_stats = [GuidanceStats() for _ in self.envs]  # one per env
        self.trace: list[dict] = []  # with record: one dict per guidance step
        self._warned = False

    @property
    def stats(self) -> GuidanceStats:
        """The counters summed over the envs."""
        total = GuidanceStats()
        for st in self.env_stats:
            total.add(st)
        return total

    @property
    def n_rows(self) -> int:
        return len(self.envs) * self.rows_per_env

    def hooks(self) -> dict[str, Callable | None]:
        """``{"guidance": ..., "x0_guidance": ...}`` for :meth:`DiffusionPolicy.sample`
        (both ``None`` at ``guidance_scale = 0``: exactly the DP sample)."""
        if self.guidance_scale == 0.0:
            return {"guidance": None, "x0_guidance": None}
        return {"guidance": self if self.mode == "sample" else None,
                "x0_guidance": self if self.mode == "x0" else None}

    def cost_and_grad(self, x: torch.Tensor, unnormalize: Callable[[torch.Tensor], torch.Tensor]
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Scaled ``L_track`` per row ``[B]`` (float64, NaN where not evaluated), its gradient
        with respect to the normalised ``x`` ``[B, 16, 10]`` (width column zero), a ``[B]``
        mask of rows whose cost and gradient are usable and one of rows that were evaluated
        (their ``tracking_cost`` did not raise)."""
        B = x.shape[0]
        if B != self.n_rows:
            raise ValueError(f"guidance was set up for {self.n_rows} rows, the sample has {B}")
        x = x.detach().requires_grad_(True)
        costs = torch.full((B,), float("nan"), dtype=torch.float64)
        ok = torch.zeros(B, dtype=torch.bool)
        evaluated = torch.zeros(B, dtype=torch.bool)
        with torch.enable_grad():
            a = env_action(unnormalize(x).to(torch.float64))
            total = a.new_zeros(())
            for i, (env, s) in enumerate(zip(self.envs, self.cost_scales)):
                rows = slice(i * self.rows_per_env, (i + 1) * self.rows_per_env)
                try:
                    c = env.tracking_cost(a[rows], gradient=self.gradient) * s
                except (ValueError, RuntimeError) as e:
                    st = self.env_stats[i]
                    st.skipped_error += self.rows_per_env
                    st.last_error = f"{type(e).__name__}: {e}"
                    self._warn(f"tracking_cost raised ({st.last_error}); those samples go unguided at that step")
                    continue
                self.env_stats[i].cost_calls += 1
                c = c.reshape(-1)
                evaluated[rows] = True
                costs[rows] = c.detach().to(torch.float64)
                finite = torch.isfinite(c.detach())
                ok[rows] = finite
                # rows with a non-finite cost would poison the sum's gradient
                total = total + torch.where(finite, c, torch.zeros_like(c)).sum()
            if total.requires_grad:
                (grad,) = torch.autograd.grad(total, x)
            else:
                grad = torch.zeros_like(x)
        grad = grad.detach().clone()
        grad[..., 9] = 0.0
        ok &= torch.isfinite(grad).flatten(1).all(1)
        return costs, grad, ok, evaluated

    def __call__(self, k: int, alpha_bar: float, x: torch.Tensor,
                 unnormalize: Callable[[torch.Tensor], torch.Tensor]) -> torch.Tensor:
        if self.guidance_scale == 0.0:
            return x
        costs, grad, ok, evaluated = self.cost_and_grad(x, unnormalize)
        nonfinite = evaluated & ~ok
        if nonfinite.any():
            self._warn(f"{int(nonfinite.sum())} sample(s) had a non-finite tracking cost or gradient at "
                       f"diffusion step {k}; that guidance step is skipped for them")
        for i, st in enumerate(self.env_stats):
            rows = slice(i * self.rows_per_env, (i + 1) * self.rows_per_env)
            st.steps += int(ok[rows].sum())
            st.skipped_nonfinite += int(nonfinite[rows].sum())
        if self.record:
            self.trace.append({"k": k, "alpha_bar": alpha_bar, "cost": costs.tolist(),
                               "grad_norm": grad.flatten(1).norm(dim=1).where(ok, torch.nan).tolist()})
        step = torch.where(ok[:, None, None], grad, torch.zeros_like(grad))
        return x - (self.guidance_scale * alpha_bar) * step.to(x.dtype)

    def _warn(self, msg: str) -> None:
        if not self._warned:
            self._warned = True
            warnings.warn(f"EADP guidance: {msg} (further ones are counted, not warned)", RuntimeWarning,
                          stacklevel=3)
