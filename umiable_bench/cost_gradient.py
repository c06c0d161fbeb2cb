"""The two ways a tracking cost's gradient is made, and the adapter that gives each the other's
form. An embodiment declares one (``Embodiment.gradient_by``):

- ``"adjoint"``: it writes ``tracking_cost_grad``, the cost and its gradient in numpy (the
  chain rule written out, as the UR10e's and the UAMs' compiled adjoints); its torch
  ``tracking_cost`` is :func:`adjoint_to_torch` of it, a differentiable function whose
  backward is the adjoint's gradient.
- ``"autograd"``: it writes ``tracking_cost`` in torch (a user's robot, most simply); its
  numpy ``tracking_cost_grad`` is :func:`autograd_to_numpy` of it, torch's reverse pass.

Either way guidance, the env and a user see both forms, with one implementation behind them.
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

GRADIENT_BY = ("adjoint", "autograd")

NumpyCost = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


class _Adjoint(torch.autograd.Function):
    """A numpy cost with its gradient as a torch function of the actions (first order)."""

    @staticmethod
    def forward(ctx, actions: torch.Tensor, fn: NumpyCost) -> torch.Tensor:
        cost, grad = fn(np.ascontiguousarray(actions.detach().cpu().numpy(), dtype=np.float64))
        ctx.save_for_backward(torch.as_tensor(np.asarray(grad)).to(actions))
        return torch.as_tensor(np.asarray(cost, dtype=np.float64)).to(actions)

    @staticmethod
    def backward(ctx, cost_bar: torch.Tensor):
        (grad,) = ctx.saved_tensors
        return cost_bar[:, None, None] * grad, None


def adjoint_to_torch(fn: NumpyCost, actions: torch.Tensor) -> torch.Tensor:
    """``fn(actions as float64 numpy) -> (cost (B,), d cost / d actions)`` as a torch cost of
    ``actions [B, H, 10]`` in their dtype and device, whose gradient is ``fn``'s."""
    return _Adjoint.apply(actions, fn)


def autograd_to_numpy(cost: Callable[[torch.Tensor], torch.Tensor], actions: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """A torch cost ``cost(actions [B, H, 10]) -> [B]`` as numpy ``(cost (B,), d cost /
    d actions (B, H, 10))`` by torch's reverse pass, in float64. A row whose cost is not
    finite gets a NaN gradient (guidance skips it); the other rows' gradients are their own."""
    a = torch.tensor(np.asarray(actions, dtype=np.float64), requires_grad=True)
    with torch.enable_grad():
        c = cost(a)
        finite = torch.isfinite(c.detach())
        total = torch.where(finite, c, torch.zeros_like(c)).sum()
        grad = torch.autograd.grad(total, a, allow_unused=True)[0] if total.requires_grad else None
    g = np.zeros(a.shape) if grad is None else grad.detach().numpy().copy()
    g[~finite.numpy()] = np.nan
    return c.detach().numpy().astype(np.float64), g
