"""EADP's guidance in torch ops: the env action a candidate reads as, the twin of
``guidance_kernels.env_action`` (and, by autograd, of its pull-back), and the guidance step,
the twin of ``TrackingGuidance._step``'s one compiled pass (``guidance_kernels.guidance_step``);
checked in ``tests/test_eadp.py``."""
from __future__ import annotations

import torch

from umiable_bench.baselines.eadp import _DEGENERATE, ROT6D_GRADIENT_FLOOR, clip_per_waypoint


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


def _unit(v: torch.Tensor, floor: float) -> torch.Tensor:
    """``v / |v|`` (the env's value) with the gradient of ``v / max(|v|, floor)``: exact where
    ``|v| >= floor``, at most ``1 / floor`` times the input's below it."""
    n = v.norm(dim=-1, keepdim=True)
    exact = v / n.clamp_min(_DEGENERATE)
    capped = v / n.clamp_min(floor)
    return capped + (exact - capped).detach()


def env_action(a: torch.Tensor) -> torch.Tensor:
    """Un-normalised candidates ``[..., 16, 10]`` -> the action the env would read, differentiably.

    Positions clamped to +-``POSITION_BOUND`` (what ``tracking_cost`` accepts; no gradient
    past the bound); rot6d orthonormalised by Gram-Schmidt, the env's reading, with the
    gradient through each normalisation capped at ``1 / ROT6D_GRADIENT_FLOOR`` (near a zero
    column or parallel columns, which noisy samples hit now and then, the exact Jacobian grows
    without bound: measured, single waypoints of UAM samples got gradients of 1e4 where the
    rest had 100); a zero or near-parallel pair (what the env rejects) becomes the identity,
    without gradient; widths clamped to ``[0, MAX_WIDTH]`` and detached: the width is not guided.
    """
    from umiable_bench.env import MAX_WIDTH, POSITION_BOUND

    p = a[..., :3].clamp(-POSITION_BOUND, POSITION_BOUND)
    c0 = _unit(a[..., 3:6], ROT6D_GRADIENT_FLOOR)
    b = a[..., 6:9]
    c1 = _unit(b - (c0 * b).sum(-1, keepdim=True) * c0, ROT6D_GRADIENT_FLOOR)
    # the env's own test (actions.validate_rot6d): a column under 1e-6, or |sin| < 1e-3
    na, nb = a[..., 3:6].norm(dim=-1, keepdim=True), b.norm(dim=-1, keepdim=True)
    sin = torch.linalg.cross(a[..., 3:6], b, dim=-1).norm(dim=-1, keepdim=True) / (na * nb).clamp_min(1e-30)
    bad = (na < 1e-3) | (nb < 1e-3) | (sin < 2e-3) | ~torch.isfinite(a[..., 3:9]).all(-1, keepdim=True)
    eye = torch.tensor([1.0, 0, 0, 0, 1.0, 0], dtype=a.dtype, device=a.device)
    rot = torch.where(bad, eye, torch.cat([c0, c1], dim=-1))
    w = a[..., 9:].detach().clamp(0.0, MAX_WIDTH)
    return torch.cat([p, rot, w], dim=-1)


def cost_and_grad(guidance, x: torch.Tensor, unnormalize, tracking_cost=None):
    """``TrackingGuidance.cost_and_grad`` by torch's autograd through the whole chain: the
    un-normaliser, :func:`env_action` and each env's torch cost (scaled; ``tracking_cost(env,
    actions, gradient)``, by default the env's own ``tracking_cost``), rows whose cost raised
    or is not finite left out of the sum. Returns ``(costs, grad, ok, evaluated)`` as the
    guidance does."""
    if tracking_cost is None:
        def tracking_cost(env, actions, gradient):
            return env.tracking_cost(actions, gradient=gradient)
    B = x.shape[0]
    x = x.detach().requires_grad_(True)
    costs = torch.full((B,), float("nan"), dtype=torch.float64)
    ok = torch.zeros(B, dtype=torch.bool)
    evaluated = torch.zeros(B, dtype=torch.bool)
    n = guidance.rows_per_env
    with torch.enable_grad():
        a = env_action(unnormalize(x).to(torch.float64))
        total = a.new_zeros(())
        for i, (env, s, g) in enumerate(zip(guidance.envs, guidance.cost_scales, guidance.gradients)):
            rows = slice(i * n, (i + 1) * n)
            try:
                c = tracking_cost(env, a[rows], g) * s
            except (ValueError, RuntimeError):
                continue
            c = c.reshape(-1)
            evaluated[rows] = True
            costs[rows] = c.detach().to(torch.float64)
            finite = torch.isfinite(c.detach())
            ok[rows] = finite
            total = total + torch.where(finite, c, torch.zeros_like(c)).sum()
        grad = torch.autograd.grad(total, x)[0] if total.requires_grad else torch.zeros_like(x)
    grad = grad.detach().clone()
    grad[..., 9] = 0.0
    ok &= torch.isfinite(grad).flatten(1).all(1)
    return costs, grad, ok, evaluated
