"""EADP: embodiment-aware diffusion guidance (paper Eq. 13-14, Algorithm 1).

Before every DDIM step the normalised sample ``a_k [B, 16, 10]`` is nudged along the
gradient of the embodiment's tracking cost from the current state::

    g   = grad_{a_k} (cost_scale * L_track(env_action(unnormalize(a_k))))
    a_k <- a_k - guidance_scale * alpha_bar_k * clip(g)

``L_track`` is ``env.unwrapped.tracking_cost`` (the embodiment's controller rolled over the
candidate from the measured state, ``gradient="exact"`` through the controller's solution or
``"frozen"`` as the authors' release); the gradient flows back through
:func:`env_action` (the env's own reading of an action, see below) and the un-normalisation
into the normalised sample by autograd, i.e. by the chain rule: for the min-max normaliser
``x_env = (x - offset) / scale`` a gradient in the env's units is **divided** by ``scale`` on
its way into the sample. The authors' release (``eadp_unet_timm_policy.py``,
``convert_gradient_to_umi_coordinates``) instead multiplies the world-frame gradient by the
normaliser's scale and adds its offset, as if it were a point: a bug (an offset has no place
in a gradient, and the scale enters inverted). We do not copy it. The gripper width is never
guided (its gradient is zero by construction, so ``a_k[..., 9]`` leaves each guidance step
bit for bit as it came).

Modes (:data:`GUIDANCE_MODES`; :data:`DEFAULT_MODE` is the leaderboard's ``eadp``):

- ``"clipped"``: Algorithm 1 as the authors' release bounds it (its ``scale`` mode): ``g``
  clipped **per waypoint**, its position part to norm ``clip[0]`` = 0.05 and its rot6d part to
  ``clip[1]`` = 0.005 in the normalised sample's units (:data:`CLIP`), cost scale 1. The clip
  is what lets the paper's lambda grid work on every embodiment: the gradient at a noisy
  sample is about 100x the one at a clean sample, so an unclipped step either diverges on the
  noisy steps or does nothing on the clean ones. ``guided_steps`` G >= 1 repeats, at every
  diffusion step, guide -> denoise -> re-noise back to the same step (G - 1 times; the last
  denoise is kept), the release's inner iterations; the re-noising draws from the episode's
  generator, so the sample stays a function of the seed. ``renoise`` says how
  (:data:`RENOISE`): ``"release"`` as the release does it (``add_noise(x_{k-1}, n, k)``,
  which treats the already-noisy ``x_{k-1}`` as a clean sample) or ``"forward"``, the one-step
  forward process from ``k-1`` back to ``k`` (``sqrt(a_k / a_{k-1}) x_{k-1} + sqrt(1 -
  a_k / a_{k-1}) n``, universal guidance's self-recurrence). ``guidance_scale = 0`` is DP
  exactly.
- ``"sample"``: Algorithm 1 unclipped, with a per-embodiment cost scale (:data:`COST_SCALE`,
  below): the suite's first EADP, kept for comparison; G as above.
- ``"x0"``: the clean-sample variant: the step's predicted clean sample
  ``x0 = (a_k - sqrt(1 - alpha_bar) eps) / sqrt(alpha_bar)`` is nudged the same way (cost
  scale as in ``"sample"``, unclipped) and the DDIM update starts from it; G must be 1.
  ``guidance_scale = 0`` is DP exactly.
- ``"refine"``: the release's other path (its ``guidance`` mode, the README's tested one):
  DP samples unguided, then G times: one clipped step ``x <- x - guidance_scale * clip(g)``
  on the finished sample (no alpha_bar), re-noise it to diffusion step 1 with a quarter of
  unit noise, and denoise it in one DDIM step from step 3 (the release's smallest non-zero
  step, as it does it) to a clean sample. At ``guidance_scale = 0`` it is **not** DP: it is
  the re-noise-and-denoise projection alone, the control that says what the gradient adds.

The cost scale (:data:`COST_SCALE`, modes ``"sample"`` and ``"x0"`` only; ``"clipped"`` and
``"refine"`` take 1, as the release). Algorithm 1 is kept as written; what changes is the
unit of ``L_track``: each embodiment's cost is multiplied by a constant so that the paper's
lambda grid (0-2, 1.5 used) lands in the range where guidance lowers the cost, about half the
best lambda that ``benchmarks/guidance_scale.py --cost-scale 1`` measures. The scale is a
property of the embodiment's cost (weights, horizon, units), not of the task; an embodiment
of one's own can declare ``guidance_cost_scale`` (a number, or a dict
``{(mode, gradient): number}``), else it gets 1.

``gradient="auto"`` takes the UR10e's ``frozen`` gradient (:data:`DEFAULT_GRADIENT`) and every
other embodiment's ``exact`` one: the UR10e's exact gradient is right where it is taken but
describes the cost only within about 1e-5 normalised units of a noisy candidate (its speed and
acceleration limits switch along it), so no scale makes exact-gradient guidance there both
stable and useful. An embodiment of one's own may declare ``guidance_gradient``.

Bad input: before ``tracking_cost`` sees a candidate it is made into what the env would
read: positions clamped to the action space's +-``POSITION_BOUND`` (zero gradient beyond),
rot6d orthonormalised by a differentiable Gram-Schmidt whose gradient is capped near
degenerate columns (a degenerate pair becomes the identity, with no gradient; without the cap
a near-degenerate noisy waypoint can take a gradient 100x the rest of the sample's and make
Algorithm 1 diverge), widths clamped and detached (:func:`env_action`). A sample whose cost or
gradient is not finite, or whose embodiment's ``tracking_cost`` raises ``ValueError`` or
``RuntimeError``, is left unguided at that step; each such skip is counted in
:class:`GuidanceStats` (and warned about once per guidance object), never turned into a NaN.

The measurements behind the clip, the cost scales and the UR10e's gradient are in
``docs/EADP_NOTES.md``.
"""
from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch

from umiable_bench.baselines.diffusion import DiffusionPolicy
from umiable_bench.baselines.normalizer import LinearNormalizer

_UNNORMALIZE_ACTION = DiffusionPolicy.unnormalize_action

__all__ = ["GUIDANCE_MODES", "DEFAULT_MODE", "CLIP", "RENOISE", "GUIDANCE_GRADIENTS", "DEFAULT_GRADIENT",
           "resolve_gradient", "COST_SCALE", "cost_scale_for", "check_guidance_settings", "clip_per_waypoint",
           "GuidanceStats", "TrackingGuidance"]

GUIDANCE_MODES = ("clipped", "sample", "x0", "refine")
DEFAULT_MODE = "clipped"
# modes whose step is clipped per waypoint (and take cost scale 1)
CLIPPED_MODES = ("clipped", "refine")
# the release's per-waypoint bound on the gradient: position part, rot6d part (normalised units)
CLIP = (0.05, 0.005)
RENOISE = ("release", "forward")
# what guidance may be asked for: an embodiment's gradient mode, or "auto" (its default)
GUIDANCE_GRADIENTS = ("auto", "exact", "frozen")
# "auto" per embodiment (not listed: "exact"; an embodiment of one's own may declare
# ``guidance_gradient``): the UR10e's exact gradient holds only ~1e-5 around a noisy candidate
DEFAULT_GRADIENT: dict[str, str] = {"UR10e": "frozen"}
# L_track multipliers by guidance mode, gradient mode and embodiment (docs/EADP_NOTES.md: how they
# were chosen); an embodiment not listed gets 1
COST_SCALE: dict[str, dict[str, dict[str, float]]] = {
    "sample": {"exact": {"Oracle": 1.0, "UR10e": 5e-7, "UAM": 1e-3, "UAMDisturbed": 1e-3},
               "frozen": {"Oracle": 1.0, "UR10e": 0.1, "UAM": 1e-3, "UAMDisturbed": 1e-3}},
    "x0": {"exact": {"Oracle": 1.0, "UR10e": 5e-4, "UAM": 1e-2, "UAMDisturbed": 1e-2},
           "frozen": {"Oracle": 1.0, "UR10e": 2.0, "UAM": 1e-2, "UAMDisturbed": 1e-2}},
}
_DEGENERATE = 1e-6
# rot6d column norms below this get a capped normalisation gradient (env_action); clean
# samples' columns have norm about 1
ROT6D_GRADIENT_FLOOR = 0.25


def check_guidance_mode(mode: str) -> str:
    if mode not in GUIDANCE_MODES:
        raise ValueError(f"guidance mode {mode!r} is not one of {GUIDANCE_MODES}")
    return mode


def check_guidance_settings(mode: str, clip: Sequence[float] = CLIP, guided_steps: int = 1,
                            renoise: str = "release") -> tuple[tuple[float, float], int, str]:
    """Validate a mode's settings; returns ``(clip, guided_steps, renoise)`` normalised. A clip
    norm that is not positive and finite, a G that is not an int >= 1 (or not 1 in mode
    ``"x0"``), an unknown re-noising: a ``ValueError`` naming the value."""
    check_guidance_mode(mode)
    try:
        c = tuple(float(v) for v in clip)
    except (TypeError, ValueError):
        c = ()
    if len(c) != 2 or not all(math.isfinite(v) and v > 0 for v in c):
        raise ValueError(f"guidance clip must be two positive finite norms (position, rot6d), got {clip!r}")
    if isinstance(guided_steps, bool) or not isinstance(guided_steps, int) or guided_steps < 1:
        raise ValueError(f"guided_steps must be an int >= 1, got {guided_steps!r}")
    if mode == "x0" and guided_steps != 1:
        raise ValueError(f"guidance mode 'x0' takes guided_steps 1, got {guided_steps}")
    if renoise not in RENOISE:
        raise ValueError(f"renoise {renoise!r} is not one of {RENOISE}")
    return (c[0], c[1]), guided_steps, renoise


def clip_per_waypoint(g: torch.Tensor, clip: Sequence[float] = CLIP, mask: bool = True
                      ) -> tuple[torch.Tensor, torch.Tensor | None]:
    """``g [..., 16, 10]`` with each waypoint's position part scaled to norm at most
    ``clip[0]`` and its rot6d part to at most ``clip[1]`` (directions kept; the width column
    as it is), and a ``[..., 16, 2]`` mask of the parts that were scaled down (``None``
    without ``mask``: the guidance step needs it only for its trace)."""
    out = g.clone()
    hit = []
    for sl, bound in ((slice(0, 3), clip[0]), (slice(3, 9), clip[1])):
        part = g[..., sl]
        n = part.norm(dim=-1, keepdim=True)
        over = n > bound
        out[..., sl] = torch.where(over, part * (bound / n.clamp_min(1e-30)), part)
        hit.append(over)
    return out, (torch.cat(hit, dim=-1) if mask else None)


def check_guidance_gradient(gradient: str) -> str:
    if gradient not in GUIDANCE_GRADIENTS:
        raise ValueError(f"guidance gradient {gradient!r} is not one of {GUIDANCE_GRADIENTS}")
    return gradient


def resolve_gradient(gradient: str, embodiment: Any) -> str:
    """The gradient mode guidance asks ``embodiment``'s ``tracking_cost`` for: ``gradient``
    itself, or for ``"auto"`` the embodiment's ``guidance_gradient`` if it declares one, else
    :data:`DEFAULT_GRADIENT` by name, else ``"exact"``."""
    from umiable_bench.embodiment import check_gradient_mode

    if check_guidance_gradient(gradient) != "auto":
        return gradient
    own = getattr(embodiment, "guidance_gradient", None)
    return check_gradient_mode(own if own is not None else DEFAULT_GRADIENT.get(getattr(embodiment, "name", ""),
                                                                                "exact"))


def cost_scale_for(embodiment: Any, mode: str = DEFAULT_MODE, gradient: str = "exact") -> float:
    """The ``L_track`` multiplier of an embodiment (instance or class) for guidance ``mode``
    and ``gradient``: its own ``guidance_cost_scale`` if it declares one (a number, or a dict
    ``{(mode, gradient): number}``), else :data:`COST_SCALE` by name, else 1 (always 1 in the
    clipped modes, unless the embodiment declares one for that mode in a dict)."""
    from umiable_bench.embodiment import check_gradient_mode

    check_guidance_mode(mode)
    check_gradient_mode(gradient)
    own = getattr(embodiment, "guidance_cost_scale", None)
    if isinstance(own, dict):
        own = own.get((mode, gradient))
    elif mode in CLIPPED_MODES:
        own = None
    if own is not None:
        return float(own)
    if mode in CLIPPED_MODES:
        return 1.0
    return float(COST_SCALE[mode][gradient].get(getattr(embodiment, "name", ""), 1.0))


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

    ``mode``, ``clip``, ``guided_steps`` and ``renoise`` are the module doc's. :meth:`hooks`
    gives the keyword arguments of :meth:`DiffusionPolicy.sample` for the mode. ``env_stats``
    holds each env's counters, ``stats`` their sum; with ``record``, ``trace`` gets one dict
    per guidance step (``k``, ``alpha_bar``, the scaled cost, the gradient's norm per row and,
    in the clipped modes, the fraction of waypoint parts the clip scaled down).
    """

    def __init__(self, envs: Sequence[Any], *, guidance_scale: float, gradient: str = "auto",
                 mode: str = DEFAULT_MODE, rows_per_env: int = 1, cost_scale: float | None = None,
                 clip: Sequence[float] = CLIP, guided_steps: int = 1, renoise: str = "release",
                 record: bool = False) -> None:
        check_guidance_gradient(gradient)
        self.clip, self.guided_steps, self.renoise = check_guidance_settings(mode, clip, guided_steps, renoise)
        if isinstance(guidance_scale, bool) or not (isinstance(guidance_scale, (int, float))
                                                    and math.isfinite(guidance_scale) and guidance_scale >= 0):
            raise ValueError(f"guidance_scale must be a finite number >= 0, got {guidance_scale!r}")
        if not isinstance(rows_per_env, int) or rows_per_env < 1:
            raise ValueError(f"rows_per_env must be a positive int, got {rows_per_env!r}")
        if not envs:
            raise ValueError("guidance needs at least one env")
        self.envs = [e.unwrapped for e in envs]
        self.guidance_scale, self.gradient, self.mode = float(guidance_scale), gradient, mode
        self.rows_per_env = rows_per_env
        self.gradients = [resolve_gradient(gradient, e.embodiment) for e in self.envs]  # per env
        self.cost_scales = [float(cost_scale) if cost_scale is not None else cost_scale_for(e.embodiment, mode, g)
                            for e, g in zip(self.envs, self.gradients)]
        self.record = record
        self._affine: dict[tuple[int, torch.dtype], tuple[np.ndarray, np.ndarray]] = {}  # normaliser, in numpy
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

    def hooks(self) -> dict[str, Any]:
        """The keyword arguments of :meth:`DiffusionPolicy.sample` for this mode: the hook in
        the mode's place (``guidance``, ``x0_guidance`` or ``refine``), ``guided_steps`` and
        ``renoise``. At ``guidance_scale = 0`` every hook is ``None`` (exactly the DP sample),
        except in mode ``"refine"``, whose control at lambda 0 still refines (without a gradient
        step)."""
        on = self.guidance_scale != 0.0
        return {"guidance": self if on and self.mode in ("clipped", "sample") else None,
                "x0_guidance": self if on and self.mode == "x0" else None,
                "refine": self if self.mode == "refine" else None,
                "guided_steps": self.guided_steps, "renoise": self.renoise}

    def cost_and_grad(self, x: torch.Tensor, unnormalize: Callable[[torch.Tensor], torch.Tensor]
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Scaled ``L_track`` per row ``[B]`` (float64, NaN where not evaluated), its gradient
        with respect to the normalised ``x`` ``[B, 16, 10]`` (width column zero), a ``[B]``
        mask of rows whose cost and gradient are usable and one of rows that were evaluated
        (their ``tracking_cost`` did not raise).

        Each env's numpy cost and gradient (``tracking_cost_grad``: the embodiment's adjoint,
        or autograd's through its torch cost, as it declares) is pulled back through
        the env action (``guidance_kernels.env_action``: positions clamped to +-``POSITION_BOUND``,
        no gradient past the bound; rot6d orthonormalised by Gram-Schmidt, the env's reading,
        the gradient through each normalisation capped at ``1 / ROT6D_GRADIENT_FLOOR``; a zero
        or near-parallel pair, which the env rejects, the identity without gradient; widths
        clamped and not guided) and the normaliser's affine map. ``tests/test_eadp.py`` holds it
        to torch's autograd through the whole chain (``tests/oracles/guidance_step.py``)."""
        B = x.shape[0]
        if B != self.n_rows:
            raise ValueError(f"guidance was set up for {self.n_rows} rows, the sample has {B}")
        from umiable_bench.baselines import guidance_kernels as gk
        from umiable_bench.env import MAX_WIDTH, POSITION_BOUND

        # the policy's own un-normaliser is a per-dimension affine map: its gradient is one
        # division (the one autograd would do); any other callable goes through autograd
        norm = getattr(getattr(unnormalize, "__self__", None), "action_normalizer", None)
        affine = isinstance(norm, LinearNormalizer) and getattr(unnormalize, "__func__", None) is _UNNORMALIZE_ACTION
        x = x.detach()
        if affine:  # the normaliser's (x - offset) / scale in numpy: the same IEEE operations, in x's dtype
            xn = x.cpu().numpy()
            key = (id(norm), x.dtype)
            if key not in self._affine:
                self._affine[key] = (norm.offset.to(x.dtype).numpy().copy(), norm.scale.to(x.dtype).numpy().copy())
            offset, scale = self._affine[key]
            u = ((xn - offset) / scale).astype(np.float64)
        else:
            x = x.requires_grad_(True)
            with torch.enable_grad():
                u_t = unnormalize(x).to(torch.float64)
            u = np.ascontiguousarray(u_t.detach().numpy())
        a = np.empty_like(u)
        gk.env_action(u, POSITION_BOUND, MAX_WIDTH, _DEGENERATE, a)
        a_bar = np.zeros_like(u)
        # the bookkeeping in numpy, one tensor each at the end: the values are the autograd
        # path's, without a dozen small torch ops per denoising step
        costs = np.full(B, np.nan)
        ok = np.zeros(B, dtype=bool)
        evaluated = np.zeros(B, dtype=bool)
        for i, (env, s, g) in enumerate(zip(self.envs, self.cost_scales, self.gradients)):
            rows = slice(i * self.rows_per_env, (i + 1) * self.rows_per_env)
            try:
                c, cb = env.tracking_cost_grad(a[rows], gradient=g)
            except (ValueError, RuntimeError) as e:
                self._skip(i, e)
                continue
            self.env_stats[i].cost_calls += 1
            c = np.asarray(c, dtype=np.float64).reshape(-1) * s
            evaluated[rows] = True
            costs[rows] = c
            finite = np.isfinite(c)
            ok[rows] = finite
            a_bar[rows] = np.where(finite[:, None, None], cb * s, 0.0)  # as the sum skips them
        u_bar = np.empty_like(u)
        gk.env_action_vjp(u, a_bar, POSITION_BOUND, _DEGENERATE, ROT6D_GRADIENT_FLOOR, u_bar)
        if affine:
            grad_np = u_bar.astype(xn.dtype) / scale  # torch's .to(dtype) and division, in numpy
        else:
            (grad,) = torch.autograd.grad(u_t, x, grad_outputs=torch.from_numpy(u_bar))
            grad_np = grad.detach().numpy().copy()
        grad_np[..., 9] = 0.0
        ok &= np.isfinite(grad_np).reshape(B, -1).all(1)
        return torch.from_numpy(costs), torch.from_numpy(grad_np), torch.from_numpy(ok), torch.from_numpy(evaluated)

    def __call__(self, k: int, alpha_bar: float, x: torch.Tensor,
                 unnormalize: Callable[[torch.Tensor], torch.Tensor]) -> torch.Tensor:
        """One guidance step on ``x`` (the noisy sample, the predicted clean one or, in mode
        ``"refine"``, the finished one with ``alpha_bar = 1``)."""
        if self.guidance_scale == 0.0:
            return x
        costs, grad, ok, evaluated = self.cost_and_grad(x, unnormalize)
        clipped, raw_norm = None, None
        if self.record:  # diagnostics only: the step below does not read them
            raw_norm = grad.flatten(1).norm(dim=1)
            if self.mode in CLIPPED_MODES:
                clipped = clip_per_waypoint(grad, self.clip)[1].flatten(1).float().mean(1)
        out, ok = self._step(x, grad, ok, self.guidance_scale * alpha_bar)
        ok_np = ok.cpu().numpy()
        nonfinite = evaluated.cpu().numpy() & ~ok_np  # the counts in numpy: a few torch ops fewer per step
        if nonfinite.any():
            self._warn(f"{int(nonfinite.sum())} sample(s) had a non-finite tracking cost or gradient at "
                       f"diffusion step {k}; that guidance step is skipped for them")
        for i, st in enumerate(self.env_stats):
            rows = slice(i * self.rows_per_env, (i + 1) * self.rows_per_env)
            st.steps += int(ok_np[rows].sum())
            st.skipped_nonfinite += int(nonfinite[rows].sum())
        if self.record:
            entry = {"k": k, "alpha_bar": alpha_bar, "cost": costs.tolist(),
                     "grad_norm": raw_norm.where(ok, torch.nan).tolist()}  # before the clip
            if clipped is not None:
                entry["clipped"] = clipped.tolist()
            self.trace.append(entry)
        return out

    def _step(self, x: torch.Tensor, grad: torch.Tensor, ok: torch.Tensor, scale: float
              ) -> tuple[torch.Tensor, torch.Tensor]:
        """``x - scale * clip(grad)`` on the rows ``ok`` (the clip in the clipped modes), ``x``
        elsewhere, and ``ok`` without the rows whose step overflowed: one compiled pass
        (:func:`guidance_kernels.guidance_step`) on the CPU, the result moved back to ``x``'s
        device (``tests/oracles/guidance_step.py`` is its torch twin)."""
        from umiable_bench.baselines import guidance_kernels as gk

        xs = np.ascontiguousarray(x.detach().cpu().numpy())
        g = grad.detach()
        gs = np.ascontiguousarray((g if g.dtype == x.dtype else g.to(x.dtype)).cpu().numpy())
        out = np.empty_like(xs)
        ok_np = ok.cpu().numpy().copy()
        gk.guidance_step(xs, gs, ok_np, float(scale), self.mode in CLIPPED_MODES, float(self.clip[0]),
                         float(self.clip[1]), out)
        return torch.from_numpy(out).to(x.device), torch.from_numpy(ok_np).to(ok.device)

    def _skip(self, i: int, e: Exception) -> None:
        """Env ``i``'s ``tracking_cost`` raised: its rows go unguided at this step."""
        st = self.env_stats[i]
        st.skipped_error += self.rows_per_env
        st.last_error = f"{type(e).__name__}: {e}"
        self._warn(f"tracking_cost raised ({st.last_error}); those samples go unguided at that step")

    def _warn(self, msg: str) -> None:
        if not self._warned:
            self._warned = True
            warnings.warn(f"EADP guidance: {msg} (further ones are counted, not warned)", RuntimeWarning,
                          stacklevel=3)
