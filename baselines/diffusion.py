"""The Diffusion Policy (DP) baseline: U-Net, noise schedulers and normalisers in one module.

Training (:meth:`DiffusionPolicy.compute_loss`): epsilon prediction under ``diffusers``'
``DDPMScheduler`` (50 steps, ``squaredcos_cap_v2``, ``clip_sample``), the network
conditioned on the normalised observations. Sampling (:meth:`DiffusionPolicy.sample`): 16
steps of ``DDIMScheduler`` (eta 0, deterministic given the initial noise) from Gaussian noise
drawn with the caller's generator, so a seed fixes the sample.

Guidance hooks, for EADP (paper Algorithm 1) and its variants. Before each DDIM step, with
``k`` the diffusion step, ``alpha_bar`` its cumulative alpha and ``unnormalize`` the
differentiable map from the normalised sample to the env's action frame:

- ``guidance(k, alpha_bar, sample, unnormalize) -> sample``: replaces the noisy normalised
  sample ``a_k`` ``[B, 16, 10]`` before the network sees it (Algorithm 1:
  ``a_k - scale * alpha_bar * grad L_track(unnormalize(a_k))``);
- ``x0_guidance(k, alpha_bar, x0, unnormalize) -> x0``: replaces the step's predicted clean
  sample; the DDIM update then starts from it (the "clean-sample" variant);
- ``refine(k, 1.0, x, unnormalize) -> x``: called on the finished sample before each of the
  release's refinement passes (re-noise a little, denoise once).

Hooks get detached tensors and run with autograd in whatever mode the caller has, so they
can take gradients; the network itself runs under ``no_grad``. With no hooks, or hooks that
return their input, the sample is exactly the unguided one.

:meth:`DiffusionPolicy.predict_action` maps the env's observation dict to ``[B, 16, 10]``
actions the env accepts: un-normalised, rot6d orthonormalised by Gram-Schmidt (a degenerate
pair of columns, which never happens in practice, becomes the identity and is counted in
``rot6d_fallbacks``), positions clipped to the action space and widths to ``[0, 0.08]``.
"""
from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Callable, Mapping
from typing import Any

import torch
from torch import nn

from umiable_bench.baselines import dataset as ds
from umiable_bench.baselines.normalizer import LinearNormalizer
from umiable_bench.baselines.unet import ConditionalUnet1D, count_parameters

__all__ = ["PolicyConfig", "DiffusionPolicy", "Guidance", "orthonormalize_rot6d", "DEFAULT_DOWN_DIMS"]

# (32, 64, 128): 1.4 M parameters, about 80 ms per training step at batch 128 on two cores
DEFAULT_DOWN_DIMS = (32, 64, 128)
# Guidance(k, alpha_bar_k, sample_or_x0 [B, 16, 10] normalised, unnormalize) -> same shape
Guidance = Callable[[int, float, torch.Tensor, Callable[[torch.Tensor], torch.Tensor]], torch.Tensor]
_DEGENERATE = 1e-6


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
    """Everything that fixes a DP policy's shape and schedules (plain data, stored in every
    checkpoint)."""

    task: str
    obs_shapes: dict[str, tuple[int, ...]]
    n_obs_steps: int = ds.N_OBS_STEPS
    horizon: int = ds.HORIZON
    action_dim: int = ds.ACTION_DIM
    down_dims: tuple[int, ...] = DEFAULT_DOWN_DIMS
    diffusion_step_embed_dim: int = 128
    kernel_size: int = 5
    n_groups: int = 8
    num_train_timesteps: int = 50
    num_inference_steps: int = 16
    beta_schedule: str = "squaredcos_cap_v2"
    clip_sample: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "obs_shapes", {str(k): tuple(int(x) for x in v) for k, v in self.obs_shapes.items()})
        object.__setattr__(self, "down_dims", tuple(int(d) for d in self.down_dims))
        unknown = [k for k in self.obs_shapes if k not in ds.OBS_KEYS]
        if unknown:
            raise ValueError(f"unknown observation keys {unknown}; known: {list(ds.OBS_KEYS)}")
        if self.horizon != ds.HORIZON or self.action_dim != ds.ACTION_DIM:
            raise ValueError(f"the env's action is ({ds.HORIZON}, {ds.ACTION_DIM}), got "
                             f"({self.horizon}, {self.action_dim})")
        if not 1 <= self.num_inference_steps <= self.num_train_timesteps:
            raise ValueError(f"num_inference_steps must be in [1, {self.num_train_timesteps}]")

    @property
    def obs_keys(self) -> tuple[str, ...]:
        return tuple(self.obs_shapes)

    @property
    def obs_dim(self) -> int:
        return ds.obs_dim(self.obs_shapes)

    def to_dict(self) -> dict[str, Any]:
        """Plain types only (lists for tuples), as stored in a checkpoint."""
        d = dataclasses.asdict(self)
        d["obs_shapes"] = {k: list(v) for k, v in self.obs_shapes.items()}
        d["down_dims"] = list(self.down_dims)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "PolicyConfig":
        """Inverse of :meth:`to_dict`; an unknown or missing field is a ``ValueError``."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown policy config fields {unknown}")
        try:
            return cls(**d)
        except TypeError as e:
            raise ValueError(f"bad policy config: {e}") from None


def orthonormalize_rot6d(d6: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """rot6d ``[..., 6]`` (two columns) -> the first two columns of the nearest rotation by
    Gram-Schmidt, and a ``[...]`` mask of degenerate inputs (a zero column, or parallel
    columns), which are replaced by the identity's columns."""
    a, b = d6[..., :3], d6[..., 3:]
    na = a.norm(dim=-1, keepdim=True)
    c0 = a / na.clamp_min(_DEGENERATE)
    b = b - (c0 * b).sum(-1, keepdim=True) * c0
    nb = b.norm(dim=-1, keepdim=True)
    c1 = b / nb.clamp_min(_DEGENERATE)
    out = torch.cat([c0, c1], dim=-1)
    bad = (na[..., 0] < _DEGENERATE) | (nb[..., 0] < _DEGENERATE) | ~torch.isfinite(d6).all(-1)
    if bad.any():
        eye = torch.tensor([1.0, 0, 0, 0, 1.0, 0], dtype=d6.dtype, device=d6.device)
        out = torch.where(bad[..., None], eye, out)
    return out, bad


class DiffusionPolicy(nn.Module):
    """DP: a :class:`ConditionalUnet1D` denoiser with its observation and action normalisers.

    ``normalizers``: ``{"obs": LinearNormalizer(D), "action": LinearNormalizer(10)}``
    (identity if omitted, e.g. before loading a checkpoint's). ``unet``: an existing network
    (the EMA copy when sampling during training); built from ``config`` if omitted.
    """

    def __init__(self, config: PolicyConfig, normalizers: Mapping[str, LinearNormalizer] | None = None,
                 unet: ConditionalUnet1D | None = None) -> None:
        super().__init__()
        self.config = config
        self.unet = unet if unet is not None else self.build_unet(config)
        normalizers = normalizers or {}
        self.obs_normalizer = normalizers.get("obs") or LinearNormalizer(config.obs_dim)
        self.action_normalizer = normalizers.get("action") or LinearNormalizer(config.action_dim)
        if self.obs_normalizer.dim != config.obs_dim or self.action_normalizer.dim != config.action_dim:
            raise ValueError(f"normalisers have dims {self.obs_normalizer.dim}, {self.action_normalizer.dim}; "
                             f"the config needs {config.obs_dim}, {config.action_dim}")
        self.rot6d_fallbacks = 0
        self._train_scheduler = self._sample_scheduler = None
        self._ddim: dict[tuple[int, int], tuple[torch.Tensor, ...]] = {}  # each step's coefficients
        self._export: tuple | None = None  # (parameters, module, their versions, CompiledUnet)

    # ------------------------------------------------------------------ inference
    def denoiser(self) -> Callable[[torch.Tensor, Any, torch.Tensor], torch.Tensor]:
        """The network as the sampler calls it (under ``no_grad``). On the CPU, the
        :class:`~umiable_bench.baselines.fast_unet.CompiledUnet` inference export of the
        module's current weights (torch's outputs within float32 rounding, about 3x the speed
        of the traced and frozen module at batch 1: ``benchmarks/inference.py``), made anew
        whenever a parameter has changed since it was made (training, the EMA's updates,
        ``load_state_dict``); the module itself on any other device, or for a denoiser that is
        not a ``ConditionalUnet1D``. The module stays the truth: the export is checked against
        it (``tests/test_fast_unet.py``)."""
        if not isinstance(self.unet, ConditionalUnet1D) or self.device.type != "cpu":
            return self.unet
        c = self._export
        if c is not None and c[1] is self.unet and c[2] == [(p.data_ptr(), p._version) for p in c[0]]:
            return c[3]
        from umiable_bench.baselines.fast_unet import CompiledUnet

        params = list(self.unet.parameters())
        self._export = (params, self.unet, [(p.data_ptr(), p._version) for p in params], CompiledUnet(self.unet))
        return self._export[3]

    def _ddim_update(self, eps: torch.Tensor, k: int, x: torch.Tensor, sched) -> torch.Tensor:
        """The deterministic DDIM update (eta 0, epsilon prediction) from diffusion step ``k``
        to the sampler's next: ``x0 = (x - sqrt(1 - a_k) eps) / sqrt(a_k)``, clipped to the
        scheduler's ``clip_sample_range`` where it clips, then ``sqrt(a_prev) x0 + sqrt(1 -
        a_prev) eps``, from the scheduler's ``alphas_cumprod`` (``final_alpha_cumprod`` past the
        last step). The scheduler's own ``step`` makes the same float32 operations (the same
        bits, held in ``tests/test_diffusion.py``) at about seven times the cost, most of it
        per-call overhead; the coefficients are kept per step."""
        key = (k, sched.num_inference_steps)
        c = self._ddim.get(key)
        if c is None:
            prev = k - sched.config.num_train_timesteps // sched.num_inference_steps
            a_k = sched.alphas_cumprod[k]
            a_prev = sched.alphas_cumprod[prev] if prev >= 0 else sched.final_alpha_cumprod
            c = self._ddim[key] = ((1 - a_k) ** 0.5, a_k ** 0.5, a_prev ** 0.5, (1 - a_prev) ** 0.5)
        sqrt_beta, sqrt_a, sqrt_a_prev, direction = c
        x0 = (x - sqrt_beta * eps) / sqrt_a
        if sched.config.clip_sample:
            r = sched.config.clip_sample_range
            x0 = x0.clamp(-r, r)
        return sqrt_a_prev * x0 + direction * eps

    @staticmethod
    def build_unet(config: PolicyConfig) -> ConditionalUnet1D:
        return ConditionalUnet1D(config.action_dim, config.n_obs_steps * config.obs_dim,
                                 down_dims=config.down_dims,
                                 diffusion_step_embed_dim=config.diffusion_step_embed_dim,
                                 kernel_size=config.kernel_size, n_groups=config.n_groups)

    @property
    def n_parameters(self) -> int:
        return count_parameters(self.unet)

    @property
    def device(self) -> torch.device:
        return next(self.unet.parameters()).device

    def normalizers(self) -> dict[str, LinearNormalizer]:
        return {"obs": self.obs_normalizer, "action": self.action_normalizer}

    # ------------------------------------------------------------------ schedulers
    def _scheduler_kwargs(self) -> dict[str, Any]:
        c = self.config
        return {"num_train_timesteps": c.num_train_timesteps, "beta_schedule": c.beta_schedule,
                "clip_sample": c.clip_sample, "prediction_type": "epsilon"}

    @property
    def train_scheduler(self):
        """The ``diffusers.DDPMScheduler`` that noises training samples."""
        if self._train_scheduler is None:
            from diffusers import DDPMScheduler

            self._train_scheduler = DDPMScheduler(**self._scheduler_kwargs(), variance_type="fixed_small")
        return self._train_scheduler

    @property
    def sample_scheduler(self):
        """The ``diffusers.DDIMScheduler`` that samples (its timesteps set on every call)."""
        if self._sample_scheduler is None:
            from diffusers import DDIMScheduler

            self._sample_scheduler = DDIMScheduler(**self._scheduler_kwargs(), set_alpha_to_one=True, steps_offset=0)
        return self._sample_scheduler

    # ------------------------------------------------------------------ observations
    def flatten_obs(self, obs: Mapping[str, Any]) -> torch.Tensor:
        """The env's observation dict (batched ``[B, n_obs_steps, ...]`` per key, or one env's)
        -> ``[B, n_obs_steps, D]`` raw (see :func:`umiable_bench.baselines.dataset.flatten_obs`)."""
        x = ds.flatten_obs(obs, self.config.obs_shapes, self.config.n_obs_steps)
        return x.reshape(-1, *x.shape[-2:])

    def condition(self, obs: torch.Tensor) -> torch.Tensor:
        """Raw observations ``[B, n_obs_steps, D]`` -> the network's condition ``[B, n_obs_steps * D]``."""
        c = self.config
        if obs.ndim != 3 or tuple(obs.shape[1:]) != (c.n_obs_steps, c.obs_dim):
            raise ValueError(f"observations must be [B, {c.n_obs_steps}, {c.obs_dim}], got {list(obs.shape)}")
        return self.obs_normalizer.normalize(obs.to(self.device, torch.float32)).flatten(1)

    # ------------------------------------------------------------------ training
    def compute_loss(self, obs: torch.Tensor, action: torch.Tensor, *, generator: torch.Generator | None = None,
                     noise: torch.Tensor | None = None, timesteps: torch.Tensor | None = None) -> torch.Tensor:
        """Mean squared error of the predicted noise on a batch of raw observations
        ``[B, n_obs_steps, D]`` and actions ``[B, 16, 10]``. Noise and diffusion steps are drawn
        on the CPU from ``generator`` (so a seed fixes them on any device) unless given."""
        c = self.config
        if action.ndim != 3 or tuple(action.shape[1:]) != (c.horizon, c.action_dim):
            raise ValueError(f"actions must be [B, {c.horizon}, {c.action_dim}], got {list(action.shape)}")
        B = action.shape[0]
        if noise is None:
            noise = torch.randn((B, c.horizon, c.action_dim), generator=generator)
        if timesteps is None:
            timesteps = torch.randint(0, c.num_train_timesteps, (B,), generator=generator)
        dev = self.device
        x0 = self.action_normalizer.normalize(action.to(dev, torch.float32))
        noise, timesteps = noise.to(dev), timesteps.to(dev)
        noisy = self.train_scheduler.add_noise(x0, noise, timesteps)
        pred = self.unet(noisy, timesteps, self.condition(obs))
        return nn.functional.mse_loss(pred, noise)

    # ------------------------------------------------------------------ sampling
    def unnormalize_action(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised ``[..., 10]`` -> the env's action frame (linear, differentiable; no
        orthonormalisation or clipping: :meth:`postprocess` does those)."""
        return self.action_normalizer.unnormalize(x)

    def sample(self, obs: torch.Tensor, generator: torch.Generator | None = None, *,
               guidance: Guidance | None = None, x0_guidance: Guidance | None = None,
               refine: Guidance | None = None, guided_steps: int = 1, renoise: str = "release",
               noise: Callable[[tuple[int, ...]], torch.Tensor] | None = None,
               initial_noise: torch.Tensor | None = None,
               num_inference_steps: int | None = None) -> torch.Tensor:
        """DDIM samples ``[B, 16, 10]`` (normalised) for raw observations ``[B, n_obs_steps, D]``.

        The initial noise is drawn on the CPU from ``generator`` (or given as
        ``initial_noise``); the hooks are described in the module doc. With a ``guidance``
        hook, ``guided_steps`` G repeats each diffusion step's guide -> denoise G times, the
        sample re-noised back to the step in between (``renoise``: ``"release"`` or
        ``"forward"``, :mod:`umiable_bench.baselines.eadp`); with a ``refine`` hook the finished
        sample is refined G times (the release's refinement). The noise of both comes from
        ``noise(shape)`` (default: ``torch.randn`` with ``generator``), after the initial
        noise; without those hooks no noise is drawn after the initial noise.
        """
        c = self.config
        cond = self.condition(obs)
        B = cond.shape[0]
        if initial_noise is None:
            initial_noise = torch.randn((B, c.horizon, c.action_dim), generator=generator)
        if tuple(initial_noise.shape) != (B, c.horizon, c.action_dim):
            raise ValueError(f"initial_noise must be [{B}, {c.horizon}, {c.action_dim}], "
                             f"got {list(initial_noise.shape)}")
        if isinstance(guided_steps, bool) or not isinstance(guided_steps, int) or guided_steps < 1:
            raise ValueError(f"guided_steps must be an int >= 1, got {guided_steps!r}")
        if renoise not in ("release", "forward"):
            raise ValueError(f"renoise {renoise!r} is not one of ('release', 'forward')")
        if noise is None:
            def noise(shape):
                return torch.randn(shape, generator=generator)
        sched = self.sample_scheduler
        sched.set_timesteps(num_inference_steps or c.num_inference_steps)
        alphas = sched.alphas_cumprod
        ratio = c.num_train_timesteps // sched.num_inference_steps
        device = self.device
        x = initial_noise.to(device, torch.float32)
        net = self.denoiser()
        inner = guided_steps if guidance is not None else 1
        for t in sched.timesteps:
            k = int(t)
            alpha_bar = float(alphas[k])
            for j in range(inner):
                if guidance is not None:
                    x = self._hooked(guidance, k, alpha_bar, x, "guidance")
                with torch.no_grad():
                    eps = net(x, t.to(device), cond)
                if x0_guidance is not None:
                    x0 = (x - math.sqrt(1.0 - alpha_bar) * eps) / math.sqrt(alpha_bar)
                    guided = self._hooked(x0_guidance, k, alpha_bar, x0, "x0_guidance")
                    if not torch.equal(guided, x0):
                        # the noise that, with this x, implies the guided x0: DDIM then steps from it
                        eps = (x - math.sqrt(alpha_bar) * guided) / math.sqrt(1.0 - alpha_bar)
                with torch.no_grad():
                    prev = self._ddim_update(eps, k, x, sched)
                if j < inner - 1:
                    n = noise(tuple(x.shape)).to(device, torch.float32)
                    if renoise == "release":  # add_noise(prev, n, k): prev taken as a clean sample
                        x = math.sqrt(alpha_bar) * prev + math.sqrt(1.0 - alpha_bar) * n
                    else:  # the forward process from the previous step back to k
                        a_prev = float(alphas[k - ratio]) if k - ratio >= 0 else 1.0
                        r = alpha_bar / a_prev
                        x = math.sqrt(r) * prev + math.sqrt(1.0 - r) * n
                else:
                    x = prev
        if refine is not None:
            x = self._refine(x, refine, guided_steps, noise, cond, sched, net)
        return x

    def _refine(self, x: torch.Tensor, hook: Guidance, steps: int, noise, cond: torch.Tensor, sched,
                net) -> torch.Tensor:
        """The release's refinement of a finished sample (its ``guidance`` mode), ``steps``
        times: the hook's step at ``alpha_bar = 1``; re-noise to diffusion step
        ``t_s // 3`` (``t_s`` the smallest non-zero sampling step: 3 of 50 with 16 steps) with
        noise / 4; one DDIM step from ``t_s`` (as the release calls it) to a clean sample,
        clipped to [-1, 1] as the sampler clips (``clip_sample``)."""
        ts = [int(t) for t in sched.timesteps]
        t_s = ts[-2] if len(ts) > 1 else ts[0]
        t_n = max(t_s // 3, 0)
        a_n, a_s = float(sched.alphas_cumprod[t_n]), float(sched.alphas_cumprod[t_s])
        t_tensor = torch.tensor(t_s, device=self.device)
        for _ in range(steps):
            x = self._hooked(hook, t_s, 1.0, x, "refine")
            n = noise(tuple(x.shape)).to(self.device, torch.float32) / 4
            noisy = math.sqrt(a_n) * x + math.sqrt(1.0 - a_n) * n
            with torch.no_grad():
                eps = net(noisy, t_tensor, cond)
            x = (noisy - math.sqrt(1.0 - a_s) * eps) / math.sqrt(a_s)
            if self.config.clip_sample:
                x = x.clamp(-1.0, 1.0)
        return x

    def _hooked(self, hook: Guidance, k: int, alpha_bar: float, x: torch.Tensor, name: str) -> torch.Tensor:
        out = hook(k, alpha_bar, x.detach(), self.unnormalize_action)
        if not isinstance(out, torch.Tensor) or out.shape != x.shape:
            raise ValueError(f"{name} must return a tensor of shape {list(x.shape)}, got "
                             f"{getattr(out, 'shape', type(out).__name__)}")
        return out.detach().to(x.dtype)

    def postprocess(self, action: torch.Tensor) -> torch.Tensor:
        """Actions in the env's frame ``[..., 16, 10]`` -> ones ``step`` accepts: rot6d
        orthonormalised, positions clipped to +-``POSITION_BOUND``, widths to ``[0, MAX_WIDTH]``."""
        from umiable_bench.env import MAX_WIDTH, POSITION_BOUND

        if not torch.isfinite(action).all():
            raise RuntimeError("the policy produced a non-finite action (NaN or inf); refusing to return it")
        rot, bad = orthonormalize_rot6d(action[..., 3:9])
        n_bad = int(bad.sum())
        if n_bad:
            self.rot6d_fallbacks += n_bad
            warnings.warn(f"{n_bad} degenerate rot6d waypoint(s) replaced by the identity rotation "
                          f"({self.rot6d_fallbacks} so far)", RuntimeWarning, stacklevel=3)
        return torch.cat([action[..., :3].clamp(-POSITION_BOUND, POSITION_BOUND), rot,
                          action[..., 9:].clamp(0.0, MAX_WIDTH)], dim=-1)

    def predict_action(self, obs: Mapping[str, Any], generator: torch.Generator | None = None, *,
                       guidance: Guidance | None = None, x0_guidance: Guidance | None = None,
                       initial_noise: torch.Tensor | None = None) -> torch.Tensor:
        """The env's observation dict -> actions ``[B, 16, 10]`` (float32, on the policy's
        device) for a batch (``[B, n_obs_steps, ...]`` per key), or ``[16, 10]`` for one env's
        observation (``[n_obs_steps, ...]``). A missing key or a wrong shape is a ``ValueError``."""
        flat = ds.flatten_obs(obs, self.config.obs_shapes, self.config.n_obs_steps)
        single = flat.ndim == 2
        x = self.sample(flat.reshape(-1, *flat.shape[-2:]), generator, guidance=guidance,
                        x0_guidance=x0_guidance, initial_noise=initial_noise)
        action = self.postprocess(self.unnormalize_action(x))
        return action[0] if single else action

    def extra_repr(self) -> str:
        return f"task={self.config.task!r}, params={self.n_parameters}"
