"""DP checkpoints: one ``torch.save`` dict of tensors and plain types, loadable with
``torch.load(weights_only=True)``.

Every checkpoint holds::

    format "umiable-bench/dp", format_version, kind ("train" or "policy")
    config        PolicyConfig.to_dict(): task, observation keys and shapes, horizons, widths
    normalizer    {"obs": LinearNormalizer state, "action": ...}
    ema           the EMA weights of the U-Net (what a policy samples with)
    step          optimisation steps taken
    code_version  umiable_bench.provenance.code_version(): package version, git commit, dirty
    dataset       where the data came from: path, fingerprint, episodes, train/val episodes

A ``"train"`` checkpoint (``<out>/last.pt``, written by :mod:`umiable_bench.baselines.train`)
adds what resuming needs: ``model`` (raw weights), ``optimizer``, ``lr_scheduler``,
``train_config``, ``history``, ``rng`` and the running loss. :func:`export_checkpoint` keeps
only what inference needs (a few MB): the ``"policy"`` kind.

Writes are atomic (a temporary file beside the target, then a rename), so a process killed
while saving leaves the previous checkpoint intact. Loading a missing file is a
``FileNotFoundError``; a corrupt or truncated file, a file that is not a DP checkpoint, or a
checkpoint of another task is a :class:`CheckpointError` saying which.
"""
from __future__ import annotations

import os
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

__all__ = ["FORMAT", "FORMAT_VERSION", "CheckpointError", "save_checkpoint", "load_checkpoint",
           "policy_from_checkpoint", "load_dp_policy", "export_checkpoint", "POLICY_KEYS"]

FORMAT = "umiable-bench/dp"
FORMAT_VERSION = 1
KINDS = ("train", "policy")
POLICY_KEYS = ("format", "format_version", "kind", "config", "normalizer", "ema", "step", "code_version",
               "dataset")
TRAIN_KEYS = POLICY_KEYS + ("model", "optimizer", "lr_scheduler", "train_config", "history")


class CheckpointError(ValueError):
    """A file that cannot be used as the DP checkpoint asked for; the message says why."""


def save_checkpoint(path: str | os.PathLike[str], payload: Mapping[str, Any]) -> Path:
    """Write ``payload`` to ``path`` atomically (temporary file, fsync, rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(dict(payload), f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    try:  # make the rename itself durable
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass
    return path


def load_checkpoint(path: str | os.PathLike[str], *, task: str | None = None, kind: str | None = None,
                    map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read and check a DP checkpoint (``torch.load(weights_only=True)``).

    ``task``: refuse a checkpoint trained for another task. ``kind``: ``"train"`` refuses an
    exported policy (it cannot resume training); ``"policy"`` accepts both kinds.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001  truncated zip, bad pickle, not a torch file, ...
        raise CheckpointError(f"checkpoint {path} cannot be read (corrupt or truncated?): "
                              f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a umiable-bench DP checkpoint (no format {FORMAT!r})")
    if not isinstance(ckpt.get("format_version"), int) or ckpt["format_version"] > FORMAT_VERSION:
        raise CheckpointError(f"checkpoint {path} has format version {ckpt.get('format_version')!r}; "
                              f"this code reads up to {FORMAT_VERSION}")
    if ckpt.get("kind") not in KINDS:
        raise CheckpointError(f"checkpoint {path} has kind {ckpt.get('kind')!r}, not one of {KINDS}")
    need = TRAIN_KEYS if ckpt["kind"] == "train" else POLICY_KEYS
    missing = [k for k in need if k not in ckpt]
    if missing:
        raise CheckpointError(f"checkpoint {path} lacks {missing}")
    if kind == "train" and ckpt["kind"] != "train":
        raise CheckpointError(f"checkpoint {path} is an exported policy (weights only); it cannot resume training")
    cfg = ckpt["config"]
    if not isinstance(cfg, dict) or "task" not in cfg:
        raise CheckpointError(f"checkpoint {path} has no config with a task")
    if task is not None and cfg["task"] != task:
        raise CheckpointError(f"checkpoint {path} was trained for task {cfg['task']!r}, not {task!r}")
    return ckpt


def policy_from_checkpoint(ckpt: Mapping[str, Any], *, weights: str = "ema",
                           device: str | torch.device = "cpu", path: Any = "checkpoint"):
    """A :class:`~umiable_bench.baselines.diffusion.DiffusionPolicy` (eval mode) from a loaded
    checkpoint, with its ``"ema"`` (default) or raw ``"model"`` weights."""
    from umiable_bench.baselines.diffusion import DiffusionPolicy, PolicyConfig
    from umiable_bench.baselines.normalizer import LinearNormalizer

    if weights not in ("ema", "model") or weights not in ckpt:
        raise CheckpointError(f"{path} has no {weights!r} weights")
    try:
        config = PolicyConfig.from_dict(ckpt["config"])
        normalizers = {k: LinearNormalizer.from_state_dict(ckpt["normalizer"][k]) for k in ("obs", "action")}
        policy = DiffusionPolicy(config, normalizers)
        policy.unet.load_state_dict(ckpt[weights])
    except (ValueError, KeyError, TypeError, RuntimeError) as e:
        raise CheckpointError(f"{path} does not describe a valid DP policy: {e}") from None
    return policy.to(device).eval()


def load_dp_policy(path: str | os.PathLike[str], *, task: str | None = None,
                   device: str | torch.device = "cpu"):
    """Load a checkpoint of either kind as an inference-ready DP policy (EMA weights)."""
    return policy_from_checkpoint(load_checkpoint(path, task=task), device=device, path=path)


def export_checkpoint(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> Path:
    """Write the inference part of checkpoint ``src`` (EMA weights, normalisers, config, code
    version, step, dataset) to ``dst`` as a ``"policy"`` checkpoint."""
    ckpt = load_checkpoint(src)
    out = {k: ckpt[k] for k in POLICY_KEYS}
    out["kind"] = "policy"
    policy_from_checkpoint(out, path=src)  # refuse to ship something that does not load
    return save_checkpoint(dst, out)
