"""The UAM's tracking cost in torch, autograd through a torch QP layer (:class:`BoxQP`): the twin
of ``UAM.tracking_cost_grad`` (the residuals and their pull-back compiled, the QP's
sensitivity written out), checked in ``tests/test_uam.py``."""
from __future__ import annotations

import numpy as np
import torch

from umiable_bench import geometry as geo
from umiable_bench.embodiments.box_qp import SOLVERS, _c, solve_box_qp
from umiable_bench.embodiments.proxsuite_qp import ProxsuiteBoxQP
from oracles import geometry_t as gt


def uam_tracking_cost(uam, model, data, actions: torch.Tensor, gradient: str = "exact",
                      solver: str = "active_set") -> torch.Tensor:
    """``L_track`` of relative actions ``[B, 16, 10]``: the cost's MPC problem from the
    measured state (the embodiment's own, kept per state), its QP's solution for each action's
    references at the knots (``solver``: ``box_qp.SOLVERS``), the weighted EE residuals summed;
    ``gradient="frozen"`` holds the solution fixed."""
    cfg = uam.cost_config
    c = uam._cost_terms(data)
    prob = c["prob"]

    def t(a):
        return torch.as_tensor(a, dtype=actions.dtype)

    T_ref = t(c["T_now_np"]) @ gt.vec9_to_pose_t(actions[..., :9])
    idx = c["idx"].tolist()
    if idx[-1] >= actions.shape[1]:
        raise ValueError(f"cost horizon {cfg.horizon} x {cfg.dt} s is longer than the action")
    p_ref, R_ref = T_ref[:, idx, :3, 3], T_ref[:, idx, :3, :3]
    R_ee = t(prob.R_ee).expand_as(R_ref)
    r0 = torch.cat([t(prob.p_ee) - p_ref, gt.rotation_error_t(R_ee, R_ref)], dim=-1) + t(prob.r_ee_drift)
    B = actions.shape[0]
    g = t(prob.g_fixed) + r0.reshape(B, -1) @ t(prob.G_ee.T)
    du = BoxQP.apply(g, prob.H, prob.lb, prob.ub, solver)
    if gradient == "frozen":
        du = du.detach()
    # the estimated wrench's closed-loop shift: a constant of the state (UAM._cost_terms)
    r = r0 + (du @ t(prob.M_ee.T)).reshape(B, cfg.horizon, 6) + t(c["sag"])
    return (t(prob.w_ee.reshape(cfg.horizon, 6)) * r * r).sum(dim=(-1, -2))


_PROXSUITE: dict[int, ProxsuiteBoxQP] = {}  # BoxQP's persistent solvers, one set per size


class BoxQP(torch.autograd.Function):
    """``x* = argmin 0.5 x^T H x + g^T x, lo <= x <= hi`` for a batch ``g [B, n]`` with fixed
    numpy ``H (n, n)`` and bounds ``lo, hi (n,)`` (or batched ``(B, n, n)``, ``(B, n)``);
    differentiable in ``g``. ``solver``: ``active_set`` (:func:`solve_box_qp` from the clipped
    unconstrained minimiser) or ``proxsuite`` (:meth:`ProxsuiteBoxQP.solve`, warm-started from
    the last call of the same size); both give the same exact solution."""

    @staticmethod
    def forward(ctx, g, H, lo, hi, solver="active_set"):
        g_np = g.detach().cpu().double().numpy()
        B, n = g_np.shape
        H = np.broadcast_to(H, (B, n, n))
        lo, hi = np.broadcast_to(lo, (B, n)), np.broadcast_to(hi, (B, n))
        if solver == "proxsuite":
            sol = _PROXSUITE.setdefault(n, ProxsuiteBoxQP(n)).solve(_c(H), g_np, _c(lo), _c(hi))
        elif solver == "active_set":
            sol = solve_box_qp(H, g_np, lo, hi)
        else:
            raise ValueError(f"solver {solver!r} is not one of {SOLVERS}")
        ctx.sol = sol
        return torch.from_numpy(sol.x).to(g)

    @staticmethod
    def backward(ctx, x_bar):
        g_bar, _ = ctx.sol.vjp(x_bar.detach().cpu().double().numpy())
        return torch.from_numpy(g_bar).to(x_bar), None, None, None, None
