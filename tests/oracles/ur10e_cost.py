"""The UR10e's tracking cost in torch, autograd through the same 50 Hz rollout: the twin of
``UR10e.tracking_cost_grad`` (the cost and its adjoint in one compiled call), checked in
``tests/test_ur10e.py``. The rollout's own reverse pass (``VelocityLimitedIK.rollout_vjp``)
carries the gradient through the QPs; the reference's slerp sampling and the cost are torch's."""
from __future__ import annotations

import numpy as np
import torch

from umiable_bench import geometry as geo
from umiable_bench.embodiments.ur10e.ik import VelocityLimitedIK
from umiable_bench.reference import CONTROL_DT, POLICY_DT
from oracles import geometry_t as gt


def interpolate_waypoints_t(T_anchor, T_waypoints, substeps: int):
    """Torch twin of ``Reference``'s sampling at ``substeps`` knots per waypoint: the
    poses at ``t = (j + 1) dt / substeps`` for ``j < H * substeps``, from the anchor
    ``T_anchor (4, 4)`` through ``T_waypoints (B, H, 4, 4)``; linear in position, slerp
    (the short way) in rotation, differentiable in the waypoints. Returns positions
    ``(B, H * substeps, 3)`` and rotations ``(B, H * substeps, 3, 3)``."""
    B, H = T_waypoints.shape[:2]
    anchor = T_anchor.to(T_waypoints).expand(B, 1, 4, 4)
    poses = torch.cat([anchor, T_waypoints], dim=1)
    j = torch.arange(1, H * substeps + 1, device=T_waypoints.device)
    seg = (j - 1) // substeps  # waypoint interval of knot j: from pose seg to pose seg + 1
    s = ((j - seg * substeps).to(T_waypoints.dtype) / substeps)
    p0, p1 = poses[:, seg, :3, 3], poses[:, seg + 1, :3, 3]
    R0, R1 = poses[:, seg, :3, :3], poses[:, seg + 1, :3, :3]
    p = (1 - s)[:, None] * p0 + s[:, None] * p1
    R = gt.slerp_t(R0, R1, s.expand(B, -1))
    # the knots on waypoints are the waypoints themselves (slerp at s = 1 only to rounding)
    on = s == 1
    R = torch.where(on[None, :, None, None], R1, R)
    return p, R


class _IKRollout(torch.autograd.Function):
    """Predicted tcp trajectory of the IK rollout as a differentiable function of the refs."""

    @staticmethod
    def forward(ctx, p_ref, R_ref, ik, q0, v0, dt, solver):
        xs, Rs, tape = ik.rollout(q0, v0, p_ref.detach().cpu().double().numpy(),
                                  R_ref.detach().cpu().double().numpy(), dt, solver)
        ctx.ik, ctx.tape = ik, tape
        return (torch.from_numpy(xs).to(dtype=p_ref.dtype, device=p_ref.device),
                torch.from_numpy(Rs).to(dtype=R_ref.dtype, device=R_ref.device))

    @staticmethod
    def backward(ctx, x_bar, R_bar):
        p_bar, Rr_bar = ctx.ik.rollout_vjp(ctx.tape, x_bar.detach().cpu().double().numpy(),
                                           R_bar.detach().cpu().double().numpy())
        return (torch.from_numpy(p_bar).to(x_bar), torch.from_numpy(Rr_bar).to(R_bar),
                None, None, None, None, None)


def tracking_cost_from_prediction(x_pred, R_pred, p_ref, R_ref, rotation_weight: float):
    """``sum_t |x_t - p_ref_t|^2 + w_R |e_R(R_t, R_ref_t)|^2`` over the horizon: ``[B]``."""
    e_R = gt.rotation_error_t(R_pred, R_ref)
    return ((x_pred - p_ref) ** 2).sum(dim=(-1, -2)) + rotation_weight * (e_R ** 2).sum(dim=(-1, -2))


def predict_tcp(ik: VelocityLimitedIK, q0: np.ndarray, v0: np.ndarray, T_now: torch.Tensor,
                T_ref: torch.Tensor, waypoint_dt: float, control_dt: float, solver: str = "active_set"):
    """The tcp poses ``(x (B, H, 3), R (B, H, 3, 3))`` the controller reaches at the ``H``
    waypoints of ``T_ref (B, H, 4, 4)`` (arm base frame), rolled at the control rate from
    ``(q0, v0)`` on the reference the env's :class:`~umiable_bench.reference.Reference`
    builds from them (anchored at ``T_now``); differentiable in ``T_ref``."""
    substeps = int(round(waypoint_dt / control_dt))
    if abs(substeps * control_dt - waypoint_dt) > 1e-9:
        raise ValueError(f"the waypoint spacing {waypoint_dt} is not a multiple of the control step {control_dt}")
    B, Hn = T_ref.shape[:2]
    p_fine, R_fine = interpolate_waypoints_t(T_now, T_ref, substeps)
    q0b = np.broadcast_to(np.asarray(q0, dtype=float), (B, ik.arm.n))
    v0b = np.broadcast_to(np.asarray(v0, dtype=float), (B, ik.arm.n))
    x_all, R_all = _IKRollout.apply(p_fine, R_fine, ik, q0b, v0b, control_dt, solver)
    at = torch.arange(substeps - 1, Hn * substeps, substeps, device=T_ref.device)
    return x_all[:, at], R_all[:, at]


def ik_tracking_cost(ik: VelocityLimitedIK, q0: np.ndarray, v0: np.ndarray, T_now: np.ndarray,
                     actions: torch.Tensor, waypoint_dt: float, control_dt: float, gradient: str = "exact",
                     solver: str = "active_set") -> torch.Tensor:
    """``L_track`` of relative actions ``[B, H, 10]`` (relative to ``T_now``, the tcp pose in
    the arm's base frame) from joint state ``(q0, v0)``: the 50 Hz controller rolled over the
    action's whole horizon (:func:`predict_tcp`), the cost summed at the waypoints.

    ``exact``: gradient through the rollout. ``frozen``: the predicted trajectory is held
    fixed, so the gradient is ``2 (ref - pred)`` weighted (the authors' release).
    """
    if gradient not in ("exact", "frozen"):
        raise ValueError(f"gradient mode {gradient!r} is not one of ('exact', 'frozen')")
    T_rel = gt.vec9_to_pose_t(actions[..., :9])
    T0 = torch.as_tensor(T_now, dtype=actions.dtype, device=actions.device)
    T_ref = T0 @ T_rel
    p_ref, R_ref = T_ref[..., :3, 3], T_ref[..., :3, :3]
    x_pred, R_pred = predict_tcp(ik, q0, v0, T0, T_ref, waypoint_dt, control_dt, solver)
    if gradient == "frozen":
        x_pred, R_pred = x_pred.detach(), R_pred.detach()
    return tracking_cost_from_prediction(x_pred, R_pred, p_ref, R_ref, ik.config.cost_rotation_weight)


def ur10e_tracking_cost(arm, model, data, actions: torch.Tensor, gradient: str = "exact",
                        solver: str = "active_set") -> torch.Tensor:
    """``UR10e.tracking_cost``'s autograd twin: the 50 Hz controller rolled from ``arm``'s
    current state over the action (relative to the measured tcp pose, as ``step`` reads it)."""
    x, R, _ = arm.arm.fk_jacobian_compiled(data.qpos[arm.qadr])
    return ik_tracking_cost(arm.ik, arm.q_cmd.copy(), arm.v_cmd.copy(), geo.make_pose(x[0], R[0]), actions,
                            POLICY_DT, CONTROL_DT, gradient, solver)
