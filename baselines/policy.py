"""The DP and EADP baselines as policies and agents: what ``load_policy`` returns and what the
leaderboard runs as ``dp`` and ``eadp``.

::

    from umiable_bench.baselines import load_policy

    policy = load_policy("PegInHole", method="eadp", guidance_scale=1.5)   # the shipped checkpoint
    action = policy.act(obs, env)                                          # (16, 10) numpy

A :class:`Policy` is a :class:`~umiable_bench.baselines.diffusion.DiffusionPolicy` and a
method: ``"dp"`` samples it as it is; ``"eadp"`` guides every DDIM step with the env's
tracking cost (:mod:`umiable_bench.baselines.eadp`). Checkpoints: the shipped
``baselines/checkpoints/<Task>.pt`` unless ``checkpoint=`` names a file (``umiable train``'s
``policy.pt`` or ``last.pt``); a checkpoint of another task than asked, or than the env's, is
a clear error, as is an observation with a missing key or a wrong shape.

The agents (:class:`DPAgent`, :class:`EADPAgent`, registered as ``dp`` and ``eadp``; the
refinement :class:`RefineAgent`, ``eadp_refine``; the cost-ranked sampler
:class:`RankedAgent`, ``dp_ranked``) load the
checkpoint of the env's task on the first ``reset`` (or the one given) and keep one torch
generator per env, seeded from the episode seed at ``reset``: the initial noise of every
call, and so the whole episode, is a function of that seed, and DP and EADP start each call
from the same noise. ``act_batch`` runs one network call for a batch of envs (each env's
noise from its own generator; for EADP each row is guided by its own env's tracking cost).
"""
from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from umiable_bench.agent import Agent
from umiable_bench.baselines.eadp import (CLIP, DEFAULT_MODE, GuidanceStats, TrackingGuidance,
                                          check_guidance_settings)

__all__ = ["METHODS", "CHECKPOINT_DIR", "checkpoint_path", "load_policy", "Policy", "DPAgent", "EADPAgent",
           "RefineAgent", "RankedAgent"]

METHODS = ("dp", "eadp")
CHECKPOINT_DIR = Path(__file__).resolve().parent / "checkpoints"


def checkpoint_path(task: str) -> Path:
    """Where the shipped checkpoint of ``task`` lives (``baselines/checkpoints/<Task>.pt``)."""
    return CHECKPOINT_DIR / f"{task}.pt"


def _check_task(task: str) -> None:
    import umiable_bench  # noqa: F401  (registers the built-in tasks)
    from umiable_bench import registry

    if not isinstance(task, str) or task not in registry.TASKS:
        raise ValueError(f"unknown task {task!r}; known tasks: {sorted(registry.TASKS)}")


def load_policy(task: str, method: str = "dp", guidance_scale: float = 1.5, gradient: str = "auto",
                checkpoint: str | os.PathLike[str] | None = None, *, mode: str = DEFAULT_MODE,
                cost_scale: float | None = None, clip: tuple[float, float] = CLIP, guided_steps: int = 1,
                renoise: str = "release", device: str | torch.device = "cpu") -> "Policy":
    """The ``method`` policy (``"dp"`` or ``"eadp"``) of ``task`` from its shipped checkpoint,
    or from ``checkpoint``. ``guidance_scale`` (lambda), ``gradient`` (``"exact"``,
    ``"frozen"`` or ``"auto"``: each embodiment's default, frozen on the UR10e and exact
    elsewhere, :data:`~umiable_bench.baselines.eadp.DEFAULT_GRADIENT`), ``mode``
    (``"clipped"``: Algorithm 1 with the release's per-waypoint clip, the default;
    ``"sample"``: unclipped with a cost scale; ``"x0"``: the clean-sample variant;
    ``"refine"``: the release's refinement), ``cost_scale`` (default: the embodiment's,
    :data:`~umiable_bench.baselines.eadp.COST_SCALE`; 1 in the clipped modes), ``clip``,
    ``guided_steps`` and ``renoise`` (:mod:`umiable_bench.baselines.eadp`) matter for EADP only.

    Errors: an unknown task or method is a ``ValueError``; a missing file a
    ``FileNotFoundError`` saying how to make one; a checkpoint of another task, or a file that
    is not a DP checkpoint, a :class:`~umiable_bench.baselines.checkpoint.CheckpointError`.
    """
    _check_task(task)
    if method not in METHODS:
        raise ValueError(f"method {method!r} is not one of {METHODS}")
    from umiable_bench.baselines.checkpoint import load_dp_policy

    if checkpoint is None:
        path = checkpoint_path(task)
        if not path.is_file():
            raise FileNotFoundError(
                f"no shipped checkpoint for {task} at {path}; train one (umiable train --task {task} "
                f"--data data/{task}.zarr --out runs/{task}) and pass checkpoint='runs/{task}/policy.pt'")
    else:
        path = Path(checkpoint)
    dp = load_dp_policy(path, task=task, device=device)
    return Policy(dp, method=method, guidance_scale=guidance_scale if method == "eadp" else 0.0,
                  gradient=gradient, mode=mode, cost_scale=cost_scale, clip=clip, guided_steps=guided_steps,
                  renoise=renoise, source=str(path))


class Policy:
    """A DP network and a sampling method; ``act(obs, env) -> (16, 10)`` numpy.

    ``guidance_scale = 0`` (always for ``"dp"``) samples exactly as DP. ``stats`` counts the
    guidance steps taken and skipped (a non-finite cost or gradient, a cost that raised) over
    every call since it was made or :meth:`reset_stats`.
    """

    def __init__(self, dp, *, method: str = "dp", guidance_scale: float = 0.0, gradient: str = "auto",
                 mode: str = DEFAULT_MODE, cost_scale: float | None = None, clip: tuple[float, float] = CLIP,
                 guided_steps: int = 1, renoise: str = "release", source: str = "") -> None:
        from umiable_bench.baselines.eadp import check_guidance_gradient

        if method not in METHODS:
            raise ValueError(f"method {method!r} is not one of {METHODS}")
        check_guidance_gradient(gradient)
        self.clip, self.guided_steps, self.renoise = check_guidance_settings(mode, clip, guided_steps, renoise)
        if isinstance(guidance_scale, bool) or not isinstance(guidance_scale, (int, float)) or \
                not np.isfinite(guidance_scale) or guidance_scale < 0:
            raise ValueError(f"guidance_scale must be a finite number >= 0, got {guidance_scale!r}")
        if method == "dp" and guidance_scale != 0:
            raise ValueError("method 'dp' takes no guidance (guidance_scale must be 0); use method='eadp'")
        # mode "refine" refines even at lambda 0 (its control); every other mode is DP there
        self.guided = method == "eadp" and (guidance_scale > 0 or mode == "refine")
        self.dp = dp.eval()
        self.method, self.guidance_scale = method, float(guidance_scale)
        self.gradient, self.mode, self.cost_scale = gradient, mode, cost_scale
        self.source = source
        # which weights: the first 12 hex digits of the checkpoint file's sha256 ("" if none)
        self.checkpoint_sha = _file_sha(source) if source else ""
        self.stats = GuidanceStats()
        self.last_trace: list[dict] = []

    @property
    def task(self) -> str:
        return self.dp.config.task

    def reset_stats(self) -> None:
        self.stats = GuidanceStats()

    def check_env(self, env) -> None:
        """A ``ValueError`` unless ``env`` runs this policy's task."""
        name = getattr(getattr(env.unwrapped, "task", None), "name", None)
        if name != self.task:
            raise ValueError(f"this policy was trained for task {self.task!r} ({self.source or 'no file'}); "
                             f"the env runs {name!r}")

    def sample(self, obs: Mapping[str, Any], envs: Sequence[Any], *, rows_per_env: int = 1,
               generator: torch.Generator | None = None, initial_noise: torch.Tensor | None = None,
               generators: Sequence[torch.Generator] | None = None,
               env_stats: Sequence[GuidanceStats] | None = None, record: bool = False) -> torch.Tensor:
        """Actions ``[B, 16, 10]`` (torch, valid for the env) for a batched observation dict
        (``[B, n_obs_steps, ...]`` per key; one env's ``[n_obs_steps, ...]`` is ``B = 1``), ``envs[i]`` owning rows
        ``[i * rows_per_env, (i + 1) * rows_per_env)``. The noise comes from ``generator`` or
        ``initial_noise``. Guidance counters are added to :attr:`stats` and, per env, to
        ``env_stats[i]``; with ``record`` the call's per-step trace (cost and gradient norm per
        row) is kept in ``self.last_trace``. Noise drawn after the initial noise (re-noising
        with ``guided_steps`` > 1, mode ``"refine"``) comes from ``generators[i]`` for env ``i``'s
        rows if given (what the agents do: each episode's from its own), else from ``generator``."""
        for e in envs:
            self.check_env(e)
        flat = self.dp.flatten_obs(obs)
        if flat.shape[0] != len(envs) * rows_per_env:
            raise ValueError(f"{flat.shape[0]} observations for {len(envs)} env(s) x {rows_per_env} row(s)")
        hooks: dict[str, Any] = {}
        guide = None
        if self.guided:
            guide = TrackingGuidance(envs, guidance_scale=self.guidance_scale, gradient=self.gradient,
                                     mode=self.mode, rows_per_env=rows_per_env, cost_scale=self.cost_scale,
                                     clip=self.clip, guided_steps=self.guided_steps, renoise=self.renoise,
                                     record=record)
            hooks = guide.hooks()
            if generators is not None:
                if len(generators) != len(envs):
                    raise ValueError(f"{len(generators)} generators for {len(envs)} env(s)")

                def noise(shape, gens=tuple(generators)):
                    return torch.cat([torch.randn((rows_per_env, *shape[1:]), generator=g) for g in gens])

                hooks["noise"] = noise
        x = self.dp.sample(flat, generator, initial_noise=initial_noise, **hooks)
        action = self.dp.postprocess(self.dp.unnormalize_action(x))
        if guide is not None:
            self.stats.add(guide.stats)
            for mine, theirs in zip(env_stats or (), guide.env_stats):
                mine.add(theirs)
            self.last_trace = guide.trace
        return action

    def act(self, obs: Mapping[str, Any], env, generator: torch.Generator | None = None,
            initial_noise: torch.Tensor | None = None) -> np.ndarray:
        """One env's observation (``[n_obs_steps, ...]`` per key) -> its ``(16, 10)`` action.

        The initial noise is drawn from ``generator`` (or given as ``initial_noise``); without
        either it comes from torch's global generator, so two processes give different actions.
        The evaluator seeds one ``torch.Generator().manual_seed(seed)`` per episode, after
        ``env.reset(seed=seed)``, and passes it to every call of that episode: doing the same
        gives the ``dp``/``eadp`` agent's actions of that episode."""
        return self.sample(obs, [env], generator=generator, initial_noise=initial_noise)[0].cpu().numpy()

    def act_batch(self, observations: Sequence[Mapping[str, Any]], envs: Sequence[Any],
                  generator: torch.Generator | None = None,
                  initial_noise: torch.Tensor | None = None) -> np.ndarray:
        """``N`` envs' observations -> ``(N, 16, 10)`` actions, one network call."""
        if len(observations) != len(envs):
            raise ValueError(f"{len(observations)} observations for {len(envs)} envs")
        return self.sample(stack_observations(observations), envs, generator=generator,
                           initial_noise=initial_noise).cpu().numpy()

    def __repr__(self) -> str:
        g = f", guidance_scale={self.guidance_scale}, gradient={self.gradient!r}, mode={self.mode!r}" \
            + (f", clip={self.clip}" if self.mode in ("clipped", "refine") else "") \
            + (f", guided_steps={self.guided_steps}" if self.guided_steps != 1 else "") \
            if self.method == "eadp" else ""
        return f"Policy({self.method!r}, task={self.task!r}{g})"


def _file_sha(path: str) -> str:
    import hashlib

    try:
        with open(path, "rb") as f:
            return hashlib.file_digest(f, "sha256").hexdigest()[:12]
    except OSError:
        return ""


def _mapping(obs: Any) -> Mapping[str, Any]:
    if not isinstance(obs, Mapping):
        raise ValueError(f"observation must be a dict of arrays, got {type(obs).__name__}")
    return obs


def stack_observations(observations: Sequence[Mapping[str, Any]]) -> dict[str, np.ndarray]:
    """Per-env observation dicts -> one batched dict (keys of the first; a key missing from
    another, or a shape that differs, is a ``ValueError``)."""
    if not observations:
        raise ValueError("no observations")
    keys = list(_mapping(observations[0]))
    out = {}
    for k in keys:
        parts = []
        for i, o in enumerate(observations):
            if k not in _mapping(o):
                raise ValueError(f"observation {i} lacks key {k!r} (has {sorted(o)})")
            parts.append(np.asarray(o[k]))
        shapes = {p.shape for p in parts}
        if len(shapes) > 1:
            raise ValueError(f"observation {k!r} has different shapes across envs: {sorted(shapes)}")
        out[k] = np.stack(parts)
    return out


class DPAgent(Agent):
    """The ``dp`` agent: samples the DP policy of the env's task.

    ``checkpoint``: a checkpoint file (default: the shipped one of the env's task, loaded at
    the first ``reset`` in an env of that task), or a loaded ``DiffusionPolicy``.
    """

    name = "dp"
    method = "dp"
    multi_env = True  # per-env generators and counters: episodes in several envs at once

    def __init__(self, checkpoint: str | os.PathLike[str] | Any | None = None, device: str = "cpu") -> None:
        self.checkpoint, self.device = checkpoint, device
        self._policies: dict[str, Policy] = {}
        self._generators: dict[int, torch.Generator] = {}
        self._episode_stats: dict[int, GuidanceStats] = {}
        self._last_env = None  # the env reset last: what describe() describes by default

    def _guidance_kwargs(self) -> dict[str, Any]:
        return {}

    def policy_for(self, env) -> Policy:
        """The policy for ``env``'s task (loaded once per task)."""
        return self._policy(env.unwrapped.task.name)

    def _policy(self, task: str) -> Policy:
        if task not in self._policies:
            if self.checkpoint is not None and not isinstance(self.checkpoint, (str, os.PathLike)):
                p = Policy(self.checkpoint, method=self.method, **self._guidance_kwargs())
                if p.task != task:
                    raise ValueError(f"this policy was trained for task {p.task!r} ({p.source or 'no file'}); "
                                     f"the env runs {task!r}")
            else:
                p = load_policy(task, self.method, checkpoint=self.checkpoint, device=self.device,
                                **self._guidance_kwargs())
            self._policies[task] = p
        return self._policies[task]

    def prepare(self, task: str) -> dict[str, Any]:
        """Load the checkpoint for ``task`` (a file that is truncated, not a checkpoint or
        another task's raises here, before any episode) and return its sha256 (12 hex digits):
        the weights every record of these episodes carries."""
        p = self._policy(task)
        return {"checkpoint_sha": p.checkpoint_sha} if p.checkpoint_sha else {}

    def reset(self, env, seed: int) -> None:
        self.policy_for(env)
        key = id(env.unwrapped)
        self._generators[key] = torch.Generator().manual_seed(int(seed))
        self._episode_stats[key] = GuidanceStats()
        self._last_env = env

    def _noise(self, env, rows: int = 1) -> torch.Tensor:
        key = id(env.unwrapped)
        if key not in self._generators:
            raise RuntimeError(f"{self.name}: act() before reset(env, seed) for this env; reset the agent "
                               "with the episode's seed first")
        return torch.randn((rows, 16, 10), generator=self._generators[key])

    def act(self, obs, env) -> np.ndarray:
        return self._act(obs, [env])[0]

    def act_batch(self, observations, envs) -> np.ndarray:
        if len(observations) != len(envs):
            raise ValueError(f"{len(observations)} observations for {len(envs)} envs")
        if not envs:
            return np.zeros((0, 16, 10))
        return self._act(stack_observations(observations), envs)

    def _act(self, obs, envs) -> np.ndarray:
        policy = self.policy_for(envs[0])
        noise = torch.cat([self._noise(e) for e in envs])
        stats = [self._episode_stats.setdefault(id(e.unwrapped), GuidanceStats()) for e in envs]
        gens = [self._generators[id(e.unwrapped)] for e in envs]
        return policy.sample(obs, envs, initial_noise=noise, generators=gens, env_stats=stats).cpu().numpy()

    def describe(self, env=None) -> dict[str, Any]:
        """Scalars for the episode record of ``env`` (default: the env reset last): the method,
        and for EADP its settings and guidance counters (steps guided, skipped for a
        non-finite gradient or an error), and the checkpoint's sha256 (12 hex digits)."""
        return {"method": self.method, "guidance_scale": 0.0, **self._checkpoint_field()}

    def _checkpoint_field(self) -> dict[str, str]:
        shas = sorted({p.checkpoint_sha for p in self._policies.values()})
        return {"checkpoint_sha": ",".join(shas)} if shas else {}

    def __repr__(self) -> str:
        return f"{type(self).__name__}(checkpoint={self.checkpoint!r})"


class EADPAgent(DPAgent):
    """The ``eadp`` agent: DP guided by the env's tracking cost (paper Algorithm 1), with
    ``guidance_scale`` (lambda, default 1.5 as the paper), ``gradient`` (``"auto"``: the
    embodiment's default; ``"exact"`` or ``"frozen"``), ``mode`` (default ``"clipped"``, the
    release's bounded step; ``"sample"``, ``"x0"``, ``"refine"``), ``cost_scale`` (default:
    the embodiment's), ``clip``, ``guided_steps`` and ``renoise``
    (:mod:`umiable_bench.baselines.eadp`)."""

    name = "eadp"
    method = "eadp"
    default_mode = DEFAULT_MODE

    def __init__(self, guidance_scale: float = 1.5, gradient: str = "auto", mode: str | None = None,
                 checkpoint: str | os.PathLike[str] | Any | None = None, cost_scale: float | None = None,
                 clip: tuple[float, float] = CLIP, guided_steps: int = 1, renoise: str = "release",
                 device: str = "cpu") -> None:
        from umiable_bench.baselines.eadp import check_guidance_gradient

        check_guidance_gradient(gradient)
        mode = self.default_mode if mode is None else mode
        self.clip, self.guided_steps, self.renoise = check_guidance_settings(mode, clip, guided_steps, renoise)
        super().__init__(checkpoint, device)
        self.guidance_scale, self.gradient, self.mode, self.cost_scale = guidance_scale, gradient, mode, cost_scale

    def _guidance_kwargs(self) -> dict[str, Any]:
        return {"guidance_scale": self.guidance_scale, "gradient": self.gradient, "mode": self.mode,
                "cost_scale": self.cost_scale, "clip": self.clip, "guided_steps": self.guided_steps,
                "renoise": self.renoise}

    def describe(self, env=None) -> dict[str, Any]:
        from umiable_bench.baselines.eadp import resolve_gradient

        env = self._last_env if env is None else env
        if env is None:  # never reset: nothing to describe but the settings
            key, gradient = None, self.gradient
        else:
            key, gradient = id(env.unwrapped), resolve_gradient(self.gradient, env.unwrapped.embodiment)
        s = self._episode_stats.get(key, GuidanceStats())
        extra = {}
        if self.mode in ("clipped", "refine"):
            extra = {"guidance_clip_pos": self.clip[0], "guidance_clip_rot": self.clip[1]}
        if self.guided_steps != 1:
            extra["guided_steps"] = self.guided_steps
            if self.mode != "refine":
                extra["guidance_renoise"] = self.renoise
        return {"method": self.method, "guidance_scale": float(self.guidance_scale),
                "guidance_gradient": gradient, "guidance_mode": self.mode, **extra, **s.as_dict(),
                **self._checkpoint_field()}

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(guidance_scale={self.guidance_scale}, gradient={self.gradient!r}, "
                f"mode={self.mode!r}, clip={self.clip}, guided_steps={self.guided_steps}, "
                f"checkpoint={self.checkpoint!r})")


class RefineAgent(EADPAgent):
    """The ``eadp_refine`` agent: the authors' release's refinement (its ``guidance`` mode:
    DP's sample, then ``guided_steps`` passes of one clipped tracking-cost step, a little noise
    and one denoise). At ``guidance_scale = 0`` it is that re-noise-and-denoise projection
    alone: its control, not DP."""

    name = "eadp_refine"
    default_mode = "refine"


class RankedAgent(DPAgent):
    """The ``dp_ranked`` agent: the simplest embodiment-aware sampler. Each step it draws
    ``samples`` DP samples (one network call, each env's noise from its own generator) and
    executes the one the env's tracking cost predicts cheapest (``UmiEnv.tracking_cost_knots``,
    no gradient; a tie or a non-finite cost: the first finite lowest). With ``samples=1`` it
    is DP, bit for bit. Its compute per step: ``samples`` rows of the network and one cost call
    of ``samples`` candidates (``ranked_samples`` in the record)."""

    name = "dp_ranked"

    def __init__(self, samples: int = 8, checkpoint: str | os.PathLike[str] | Any | None = None,
                 device: str = "cpu") -> None:
        if isinstance(samples, bool) or not isinstance(samples, (int, np.integer)) or samples < 1:
            raise ValueError(f"samples must be an integer >= 1, got {samples!r}")
        super().__init__(checkpoint, device)
        self.samples = int(samples)

    def act(self, obs, env) -> np.ndarray:
        return self._act(stack_observations([_mapping(obs)]), [env])[0]

    def _act(self, obs, envs) -> np.ndarray:
        policy = self.policy_for(envs[0])
        K = self.samples
        noise = torch.cat([self._noise(e, K) for e in envs])
        rows = {k: np.repeat(np.asarray(v), K, axis=0) for k, v in obs.items()}
        stats = [self._episode_stats.setdefault(id(e.unwrapped), GuidanceStats()) for e in envs]
        gens = [self._generators[id(e.unwrapped)] for e in envs]
        actions = policy.sample(rows, envs, rows_per_env=K, initial_noise=noise, generators=gens,
                                env_stats=stats).cpu().numpy()
        chosen = np.empty((len(envs), *actions.shape[1:]), dtype=actions.dtype)
        for i, e in enumerate(envs):
            cand = actions[i * K:(i + 1) * K]
            score = self.scores(e, cand) if K > 1 else np.zeros(1)
            chosen[i] = cand[int(np.argmin(np.where(np.isfinite(score), score, np.inf)))]
        return chosen

    def scores(self, env, candidates: np.ndarray) -> np.ndarray:
        """What the lowest wins by, one per candidate action ``(K, 16, 10)``: the env's predicted
        tracking cost (a subclass may rank by something else, as the privileged bound of
        ``benchmarks/trackability_bound.py`` does)."""
        return env.unwrapped.tracking_cost_knots(candidates.astype(np.float64)).sum(axis=1)

    def describe(self, env=None) -> dict[str, Any]:
        return {"method": self.name, "guidance_scale": 0.0, "ranked_samples": self.samples,
                **self._checkpoint_field()}

    def __repr__(self) -> str:
        return f"{type(self).__name__}(samples={self.samples}, checkpoint={self.checkpoint!r})"
