"""EADP's guidance step in torch ops: the twin of ``TrackingGuidance._step``'s one compiled pass
(``guidance_kernels.guidance_step``), checked in ``tests/test_eadp.py``."""
from __future__ import annotations

import torch

from umiable_bench.baselines.eadp import clip_per_waypoint


def guidance_step(x: torch.Tensor, grad: torch.Tensor, ok: torch.Tensor, scale: float, clip=None
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """``x - scale * clip(grad)`` on the rows ``ok`` (``clip``: the per-waypoint bounds, or
    None for no clip), ``x`` elsewhere, and ``ok`` without the rows whose step is not finite."""
    if clip is not None:
        grad = clip_per_waypoint(grad, clip, mask=False)[0]
    step = scale * torch.where(ok[:, None, None], grad, torch.zeros_like(grad))
    out = x - step.to(x.dtype)
    ok = ok & torch.isfinite(out).flatten(1).all(1)
    return torch.where(ok[:, None, None], out, x), ok
