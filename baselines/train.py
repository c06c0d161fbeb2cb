"""Train the DP baseline on a demonstration store: ``umiable train --task T --data D --out O``.

What a run does:

- loads the store (:class:`~umiable_bench.baselines.dataset.SequenceDataset`), splits it by
  episode (seeded), fits the normalisers on the training episodes;
- builds the policy with weights drawn from ``torch.manual_seed(seed)`` and trains it with
  AdamW, a linear warm-up then a cosine decay of the learning rate to zero at ``steps``, and
  an EMA of the weights (decay ``1 - (1 + step) ** -0.75``, capped at 0.9999, as Diffusion
  Policy's); the EMA weights are what is validated, sampled and shipped;
- every ``val_every`` steps: the validation loss (the same noise and diffusion steps every
  time, so the numbers compare) and the open-loop position error of DDIM samples over the
  first 8 waypoints, in mm;
- every ``save_every`` steps and at the end: ``<out>/last.pt`` (everything to resume) and
  ``<out>/history.json``; at the end also ``<out>/policy.pt`` (EMA weights, normalisers and
  config only: the file to ship).

Determinism and resuming: every random draw of training is a function of ``(seed, step)``
(the batch is a slice of a seeded per-epoch permutation of the training frames, the noise
and diffusion steps come from a generator seeded by the step), so a run that is stopped
and resumed from its last checkpoint takes exactly the steps an uninterrupted run takes
and ends with the same weights (on the same device and thread count). The same command
resumes: it finds ``<out>/last.pt`` and refuses if it was made with other settings or other
data. SIGINT and SIGTERM save a checkpoint at the end of the current step and raise
:class:`TrainingInterrupted`; a SIGKILL loses the steps since the last save.
"""
from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
import os
import sys
import time
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from umiable_bench.baselines import checkpoint as ckpt_mod
from umiable_bench.baselines.dataset import SequenceDataset
from umiable_bench.baselines.diffusion import DEFAULT_DOWN_DIMS, DiffusionPolicy, PolicyConfig
from umiable_bench.signals import Interrupted, SignalHandlers

__all__ = ["TrainConfig", "train", "TrainingInterrupted", "EMA", "EpochSampler", "lr_factor",
           "LAST", "POLICY", "HISTORY"]

LAST, POLICY, HISTORY = "last.pt", "policy.pt", "history.json"
# TrainConfig fields that do not change the weights a run ends with: free to differ on resume
_NOT_IDENTITY = ("data", "out", "device", "threads", "val_every", "save_every", "progress", "demo_style")


@dataclasses.dataclass
class TrainConfig:
    """A training run's settings. The defaults are sized for a CPU run of under 40 minutes
    per task on two shared cores: (32, 64, 128) is 1.4 M parameters; at batch 128 on one
    thread it trained at a steady 8.0-8.5 steps/s here while other work loaded the machine
    (validation and checkpoints included), so 15,000 steps take about 30 minutes. Two
    threads reach about 11 steps/s on an idle machine, but fell to 1.4 steps/s when another
    process shared the cores (OpenMP's threads wait on each other), hence ``threads=1``."""

    task: str
    data: str
    out: str
    steps: int = 15000
    batch_size: int = 128
    lr: float = 1e-3
    weight_decay: float = 1e-6
    warmup_steps: int = 500  # at most a tenth of ``steps`` (:meth:`warmup`): a short run reaches its peak lr
    betas: tuple[float, float] = (0.95, 0.999)
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999
    val_fraction: float = 0.1
    val_every: int = 500
    save_every: int = 500
    seed: int = 0
    device: str = "cpu"
    down_dims: tuple[int, ...] = DEFAULT_DOWN_DIMS
    diffusion_step_embed_dim: int = 128
    threads: int | None = 1  # torch CPU threads during the run (None: torch's default, all cores)
    progress: bool = True
    # A warm restart: start from this earlier run's EMA weights and normaliser (its
    # ``last.pt`` or ``policy.pt``, same task and network) with a fresh optimiser and a fresh
    # warm-up + cosine schedule over ``steps``. None: random initial weights.
    init_from: str | None = None
    # The demonstration style the data must have been collected with ("dart" or "clean", the
    # store's ``demo_style`` attribute; a store without one is "clean"); None: any. A recipe
    # names it, so a store of another style is refused rather than trained on.
    demo_style: str | None = None

    def __post_init__(self) -> None:
        self.data, self.out = str(self.data), str(self.out)
        if self.init_from is not None:
            self.init_from = str(self.init_from)
        self.down_dims = tuple(int(d) for d in self.down_dims)
        self.betas = tuple(float(b) for b in self.betas)
        for name in ("steps", "batch_size", "val_every", "save_every"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name} must be a positive int, got {v!r}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative int, got {self.seed!r}")
        if self.threads is not None and (not isinstance(self.threads, int) or self.threads < 1):
            raise ValueError(f"threads must be a positive int or None, got {self.threads!r}")
        if self.demo_style is not None:
            from umiable_bench.tasks.perturb import STYLES

            if self.demo_style not in STYLES:
                raise ValueError(f"demo_style must be one of {STYLES} or None, got {self.demo_style!r}")
        if not self.lr > 0 or self.warmup_steps < 0:
            raise ValueError(f"lr must be > 0 and warmup_steps >= 0, got {self.lr}, {self.warmup_steps}")

    def warmup(self) -> int:
        """The linear warm-up's length: ``warmup_steps``, but at most a tenth of the run, so a
        short run (a fine-tune, a smoke test) still reaches its peak ``lr`` and decays from it.
        At the shipped recipes' 15,000 steps this is the 500 they were trained with."""
        return min(self.warmup_steps, self.steps // 10)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["down_dims"], d["betas"] = list(self.down_dims), list(self.betas)
        return d

    def identity(self) -> dict[str, Any]:
        """The settings a resumed run must share with the checkpoint."""
        return {k: v for k, v in self.to_dict().items() if k not in _NOT_IDENTITY}


class TrainingInterrupted(Interrupted):
    """SIGINT or SIGTERM stopped training; the last step is saved."""

    def __init__(self, signum: int, step: int, path: Path) -> None:
        self.step, self.path = int(step), Path(path)
        super().__init__(signum, f" at step {step}; saved {path}; rerun the same command to resume")


class EMA:
    """An exponential moving average of a module's weights, Diffusion Policy's schedule:
    ``decay(step) = min(max_decay, 1 - (1 + step) ** -power)`` (0 at the first update, so
    the average starts as a copy; 0.999 by step 10,000)."""

    def __init__(self, module: nn.Module, *, power: float = 0.75, max_decay: float = 0.9999) -> None:
        self.module = copy.deepcopy(module).eval().requires_grad_(False)
        self.power, self.max_decay = power, max_decay

    def decay(self, step: int) -> float:
        return min(self.max_decay, max(0.0, 1.0 - (1.0 + step) ** -self.power))

    @torch.no_grad()
    def update(self, module: nn.Module, step: int) -> None:
        """Fold in ``module``'s weights after optimisation step ``step`` (0-based)."""
        d = self.decay(step)
        for e, p in zip(self.module.parameters(), module.parameters()):
            e.mul_(d).add_(p.detach(), alpha=1.0 - d)
        for e, b in zip(self.module.buffers(), module.buffers()):
            e.copy_(b)


def _stream(seed: int, purpose: str, index: int) -> torch.Generator:
    """An independent CPU generator for ``(seed, purpose, index)``."""
    h = hashlib.sha256(f"{seed}:{purpose}:{index}".encode()).digest()
    return torch.Generator().manual_seed(int.from_bytes(h[:8], "little") >> 1)


class EpochSampler:
    """Batches of training frames: the stream of seeded per-epoch permutations of ``frames``,
    cut into consecutive batches; batch ``step`` is a pure function of ``(seed, step)``."""

    def __init__(self, frames: torch.Tensor, batch_size: int, seed: int) -> None:
        if frames.numel() == 0:
            raise ValueError("no training frames")
        self.frames, self.batch_size, self.seed = frames, int(batch_size), int(seed)
        self._perms: dict[int, torch.Tensor] = {}

    def _perm(self, epoch: int) -> torch.Tensor:
        if epoch not in self._perms:
            if len(self._perms) > 4:
                self._perms.clear()
            n = self.frames.numel()
            self._perms[epoch] = self.frames[torch.randperm(n, generator=_stream(self.seed, "epoch", epoch))]
        return self._perms[epoch]

    def batch(self, step: int) -> torch.Tensor:
        n = self.frames.numel()
        pos = torch.arange(step * self.batch_size, (step + 1) * self.batch_size)
        epoch, off = pos // n, pos % n
        return torch.cat([self._perm(int(e))[off[epoch == e]] for e in torch.unique(epoch)])


def lr_factor(step: int, warmup: int, total: int) -> float:
    """Linear warm-up over ``warmup`` steps, then a cosine from 1 to 0 at ``total``."""
    if step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


class _Signals(SignalHandlers):
    """SIGINT/SIGTERM set a flag the loop checks after each step (main thread only); a second
    one stops at once, and the last save stands."""

    def __init__(self) -> None:
        super().__init__()
        self.received: int | None = None

    def handle(self, signum: int) -> None:
        if self.received is not None:
            raise KeyboardInterrupt
        self.received = signum


def _resolve_device(device: str) -> torch.device:
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda: no CUDA device is available here (use --device cpu)")
    if dev.type not in ("cpu", "cuda"):
        raise ValueError(f"device must be cpu or cuda, got {device!r}")
    return dev


def _atomic_json(path: Path, data: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    os.replace(tmp, path)


def _evaluate(policy: DiffusionPolicy, data: SequenceDataset, frames: torch.Tensor, seed: int) -> dict[str, float]:
    """Validation loss (fixed noise) and the open-loop position error of DDIM samples (mm,
    mean over the first 8 waypoints) on ``frames``, with ``policy``'s weights."""
    if frames.numel() == 0:
        return {}
    # at most 1024 frames for the loss, 64 for sampling, spread evenly over the validation set
    pick = frames[torch.linspace(0, frames.numel() - 1, min(1024, frames.numel())).long()]
    g = _stream(seed, "val", 0)
    total, n = 0.0, 0
    with torch.no_grad():
        for chunk in pick.split(256):
            obs, act = data.batch(chunk)
            total += float(policy.compute_loss(obs, act, generator=g)) * chunk.numel()
            n += chunk.numel()
        few = frames[torch.linspace(0, frames.numel() - 1, min(64, frames.numel())).long()]
        obs, act = data.batch(few)
        x = policy.sample(obs, _stream(seed, "val-sample", 0))
        pred = policy.postprocess(policy.unnormalize_action(x)).cpu()
    err = (pred[:, :8, :3] - act[:, :8, :3]).norm(dim=-1).mean()
    return {"val_loss": total / n, "val_pos_err_mm": 1000.0 * float(err)}


def _identity_mismatch(stored: Mapping[str, Any], wanted: Mapping[str, Any]) -> str:
    keys = sorted(set(stored) | set(wanted))
    diff = [f"{k}: {stored.get(k, '<unset>')!r} (saved) vs {wanted.get(k, '<unset>')!r}"
            for k in keys if stored.get(k) != wanted.get(k)]
    return "; ".join(diff)


def train(config: TrainConfig) -> dict[str, Any]:
    """Run (or resume, or find finished) the training run ``config`` describes (see
    :func:`_train`); ``config.threads`` holds for the run and is restored after it."""
    before = torch.get_num_threads()
    if config.threads is not None:
        torch.set_num_threads(config.threads)
    try:
        return _train(config)
    finally:
        torch.set_num_threads(before)


def _warm_start(path: str, pcfg: PolicyConfig, dataset_info: dict[str, Any]) -> DiffusionPolicy:
    """The policy a warm-restarted run starts from: ``path``'s EMA weights and normaliser.
    Refuses another task or another network. Other data (e.g. the same demonstrations and
    more) is allowed: the earlier run's dataset is recorded under ``dataset["init_from"]``,
    and its training episodes may then sit in this run's validation split, so that split's
    loss is optimistic (the closed-loop success on held-out seeds is the measure)."""
    init = ckpt_mod.load_checkpoint(path, task=pcfg.task, kind="policy")
    policy = ckpt_mod.policy_from_checkpoint(init, weights="ema", path=path)
    if policy.config != pcfg:
        raise ckpt_mod.CheckpointError(f"--init-from {path} holds a policy config {policy.config} unlike {pcfg}")
    stored = dict(init.get("dataset", {}))
    dataset_info["init_from"] = {"path": str(path), "step": int(init.get("step", 0)),
                                 **{k: stored.get(k) for k in ("path", "fingerprint", "episodes")}}
    if stored.get("fingerprint") != dataset_info["fingerprint"]:
        warnings.warn(f"--init-from {path} was trained on other data ({stored.get('path')}); this run's validation "
                      "episodes may include episodes it trained on", stacklevel=3)
    return policy


def _train(config: TrainConfig) -> dict[str, Any]:
    """Returns a summary: task, steps, final losses, parameters, seconds, steps/s of this session, paths.

    Raises ``FileNotFoundError``/``ValueError`` for a missing or wrong dataset (another task),
    :class:`~umiable_bench.baselines.checkpoint.CheckpointError` when ``<out>/last.pt`` is
    unreadable or was made with other settings or data, and :class:`TrainingInterrupted` on
    SIGINT/SIGTERM (after saving).
    """
    from tqdm import tqdm

    from umiable_bench.provenance import code_version

    cfg = config
    device = _resolve_device(cfg.device)
    out = Path(cfg.out)
    last_path = out / LAST
    data = SequenceDataset.from_path(cfg.data, task=cfg.task)
    style = data.demo_style()
    if cfg.demo_style is not None and style.name != cfg.demo_style:
        raise ValueError(f"dataset {cfg.data} holds {style.name!r} demonstrations, not the {cfg.demo_style!r} "
                         f"ones this run asks for (--demo-style); collect it with `umiable collect --style "
                         f"{cfg.demo_style}` into another --out, or delete it and rerun make")
    fingerprint = data.fingerprint()
    train_eps, val_eps = data.split(cfg.val_fraction, cfg.seed)
    train_frames, val_frames = data.episode_frames(train_eps), data.episode_frames(val_eps)
    dataset_info = {"path": str(cfg.data), "fingerprint": fingerprint, "demo_style": style.to_attrs(),
                    "episodes": data.n_episodes, "episodes_attempted": data.attrs.get("episodes_attempted"),
                    "embodiment": data.attrs.get("embodiment", "Oracle"), "frames": len(data), "train_episodes": train_eps, "val_episodes": val_eps}

    resume = None
    if last_path.exists():
        resume = ckpt_mod.load_checkpoint(last_path, task=cfg.task, kind="train")
        stored = dict(resume["train_config"])
        stored_id = {k: v for k, v in stored.items() if k not in _NOT_IDENTITY}
        diff = _identity_mismatch(stored_id, cfg.identity())
        if diff:
            raise ckpt_mod.CheckpointError(
                f"{last_path} holds a run with other settings ({diff}); rerun with the saved settings to "
                f"resume it, or use another --out (or delete {last_path}) to start over")
        if resume["dataset"].get("fingerprint") != fingerprint:
            raise ckpt_mod.CheckpointError(
                f"{last_path} was trained on other data ({resume['dataset'].get('path')}, fingerprint "
                f"{resume['dataset'].get('fingerprint')}) than {cfg.data} ({fingerprint}); use another --out "
                "to train on it")

    torch.manual_seed(cfg.seed)
    pcfg = PolicyConfig(task=cfg.task, obs_shapes=data.shapes, n_obs_steps=data.n_obs_steps,
                        down_dims=cfg.down_dims, diffusion_step_embed_dim=cfg.diffusion_step_embed_dim)
    if resume is not None:
        policy = ckpt_mod.policy_from_checkpoint(resume, weights="model", path=last_path)
        if policy.config != pcfg:
            raise ckpt_mod.CheckpointError(f"{last_path} holds a policy config {policy.config} unlike {pcfg}")
    elif cfg.init_from is not None:
        policy = _warm_start(cfg.init_from, pcfg, dataset_info)
    else:
        policy = DiffusionPolicy(pcfg, data.fit_normalizers(train_frames))
    policy = policy.to(device).train()
    ema = EMA(policy.unet, power=cfg.ema_power, max_decay=cfg.ema_max_decay)
    opt = torch.optim.AdamW(policy.unet.parameters(), lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, cfg.warmup(), cfg.steps))
    start, history, elapsed, running = 0, [], 0.0, {"sum": 0.0, "count": 0}
    if resume is not None:
        ema.module.load_state_dict(resume["ema"])
        opt.load_state_dict(resume["optimizer"])
        sched.load_state_dict(resume["lr_scheduler"])
        start, history = int(resume["step"]), list(resume["history"])
        elapsed = float(resume.get("elapsed_s", 0.0))
        running = dict(resume.get("running", running))
        if "rng" in resume:
            torch.set_rng_state(resume["rng"]["torch"])
    ema_policy = DiffusionPolicy(pcfg, policy.normalizers(), unet=ema.module)
    sampler = EpochSampler(train_frames, cfg.batch_size, cfg.seed)

    def payload(step: int) -> dict[str, Any]:
        return {"format": ckpt_mod.FORMAT, "format_version": ckpt_mod.FORMAT_VERSION, "kind": "train",
                "config": pcfg.to_dict(),
                "normalizer": {k: {n: t.cpu() for n, t in v.state_dict().items()}
                               for k, v in policy.normalizers().items()},
                "ema": {k: v.cpu() for k, v in ema.module.state_dict().items()},
                "model": {k: v.cpu() for k, v in policy.unet.state_dict().items()},
                "optimizer": opt.state_dict(), "lr_scheduler": sched.state_dict(),
                "step": step, "code_version": dict(code_version()), "dataset": dataset_info,
                "train_config": cfg.to_dict(), "history": history, "running": dict(running),
                "elapsed_s": elapsed + (time.perf_counter() - t_session), "rng": {"torch": torch.get_rng_state()}}

    def save(step: int) -> None:
        ckpt_mod.save_checkpoint(last_path, payload(step))
        _atomic_json(out / HISTORY, history)

    out.mkdir(parents=True, exist_ok=True)
    t_session = time.perf_counter()
    if cfg.progress:
        verb = ("already finished:" if start >= cfg.steps else f"resuming at step {start}:" if start
                else "training")
        print(f"{verb} {cfg.task}: ConditionalUnet1D {policy.n_parameters / 1e6:.2f} M parameters "
              f"(down_dims {list(cfg.down_dims)}), {data.n_episodes} episode{'s' * (data.n_episodes != 1)} "
              f"({len(train_eps)} train, {len(val_eps)} val), {len(data)} frame{'s' * (len(data) != 1)}, "
              f"batch {cfg.batch_size}, {cfg.steps} step{'s' * (cfg.steps != 1)}, "
              f"device {device}", file=sys.stderr)
    bar = tqdm(total=cfg.steps, initial=start, desc=f"train {cfg.task}", unit="step",
               disable=not cfg.progress, dynamic_ncols=True)
    step = start
    smooth = None
    try:
        with _Signals() as signals:
            for step in range(start, cfg.steps):
                frames = sampler.batch(step)
                obs, act = data.batch(frames)
                loss = policy.compute_loss(obs, act, generator=_stream(cfg.seed, "noise", step))
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                sched.step()
                ema.update(policy.unet, step)
                value = float(loss.detach())
                if not math.isfinite(value):
                    raise FloatingPointError(f"training loss became {value} at step {step + 1}")
                running["sum"] += value
                running["count"] += 1
                smooth = value if smooth is None else 0.95 * smooth + 0.05 * value
                done = step + 1
                bar.set_postfix(loss=f"{smooth:.4f}", lr=f"{sched.get_last_lr()[0]:.2e}", refresh=False)
                bar.update(1)
                if done % cfg.val_every == 0 or done == cfg.steps:
                    record = {"step": done, "train_loss": running["sum"] / max(1, running["count"]),
                              "lr": sched.get_last_lr()[0],
                              "elapsed_s": elapsed + (time.perf_counter() - t_session)}
                    policy.eval()
                    record.update(_evaluate(ema_policy, data, val_frames, cfg.seed))
                    policy.train()
                    history.append(record)
                    running = {"sum": 0.0, "count": 0}
                    if cfg.progress:
                        bar.write(f"step {done}: train loss {record['train_loss']:.4f}"
                                  + (f", val loss {record['val_loss']:.4f}, val position error "
                                     f"{record['val_pos_err_mm']:.1f} mm" if "val_loss" in record else ""))
                if done % cfg.save_every == 0 or done == cfg.steps or signals.received is not None:
                    save(done)
                if signals.received is not None and done < cfg.steps:
                    raise TrainingInterrupted(signals.received, done, last_path)
    finally:
        bar.close()
    ckpt_mod.export_checkpoint(last_path, out / POLICY)
    session = time.perf_counter() - t_session
    last = history[-1] if history else {}
    summary = {"task": cfg.task, "steps": cfg.steps, "resumed_from": start, "params": policy.n_parameters,
               "batch_size": cfg.batch_size, "session_s": session,
               "steps_per_s": (cfg.steps - start) / session if cfg.steps > start and session > 0 else None,
               "elapsed_s": elapsed + session, "train_loss": last.get("train_loss"),
               "val_loss": last.get("val_loss"), "val_pos_err_mm": last.get("val_pos_err_mm"),
               "last": str(last_path), "policy": str(out / POLICY)}
    return summary
