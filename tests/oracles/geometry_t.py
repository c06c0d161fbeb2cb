"""Torch twins of ``umiable_bench.geometry`` (suffix ``_t``), for the tests' autograd oracles:
actions to poses, the rotation error, slerp and the SO(3) exp/log under it. Only
differentiable torch ops, float32 and float64, any device, and no NaN gradients at the special
points (zero rotation, rotation by pi); held to the numpy functions in ``tests/test_geometry.py``."""
from __future__ import annotations

import torch

from umiable_bench.geometry import _SMALL_ANGLE_SQ, _TINY, _check_last, _log_parts


def _normalize_t(v: torch.Tensor) -> torch.Tensor:
    # sqrt of a clamped square sum keeps the gradient finite at v = 0.
    n = torch.sqrt(torch.sum(v * v, dim=-1, keepdim=True).clamp_min(_TINY * _TINY))
    return v / n


def _eye_t(like: torch.Tensor) -> torch.Tensor:
    return torch.eye(3, dtype=like.dtype, device=like.device)


def rot6d_to_mat_t(d6: torch.Tensor) -> torch.Tensor:
    """Torch twin of :func:`rot6d_to_mat` (differentiable Gram-Schmidt)."""
    _check_last(d6, (6,), "rot6d_to_mat_t")
    c0 = _normalize_t(d6[..., :3])
    b = d6[..., 3:]
    c1 = _normalize_t(b - torch.sum(c0 * b, dim=-1, keepdim=True) * c0)
    c2 = torch.linalg.cross(c0, c1, dim=-1)
    return torch.stack([c0, c1, c2], dim=-1)


def skew_t(w: torch.Tensor) -> torch.Tensor:
    """Torch twin of :func:`skew`."""
    _check_last(w, (3,), "skew_t")
    x, y, z = w.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([
        torch.stack([o, -z, y], dim=-1),
        torch.stack([z, o, -x], dim=-1),
        torch.stack([-y, x, o], dim=-1),
    ], dim=-2)


def vee_t(S: torch.Tensor) -> torch.Tensor:
    """Torch twin of :func:`vee`."""
    _check_last(S, (3, 3), "vee_t")
    return torch.stack([S[..., 2, 1], S[..., 0, 2], S[..., 1, 0]], dim=-1)


def so3_exp_t(w: torch.Tensor) -> torch.Tensor:
    """Torch twin of :func:`so3_exp` (finite gradients at w = 0)."""
    _check_last(w, (3,), "so3_exp_t")
    th2 = torch.sum(w * w, dim=-1)[..., None, None]
    small = th2 < _SMALL_ANGLE_SQ
    # Substituting 1 in the unused branch keeps its gradient finite.
    th = torch.sqrt(torch.where(small, torch.ones_like(th2), th2))
    a = torch.where(small, 1 - th2 / 6 + th2 * th2 / 120, torch.sin(th) / th)
    b = torch.where(small, 0.5 - th2 / 24 + th2 * th2 / 720,
                    0.5 * (torch.sin(th / 2) / (th / 2)) ** 2)
    K = skew_t(w)
    return _eye_t(w) + a * K + b * (K @ K)


def so3_log_t(R: torch.Tensor) -> torch.Tensor:
    """Torch twin of :func:`so3_log` (finite gradients at identity and at pi)."""
    _check_last(R, (3, 3), "so3_log_t")
    v, c = _log_parts(R, torch)
    s2 = torch.sum(v * v, dim=-1)
    small = s2 < _SMALL_ANGLE_SQ
    s = torch.sqrt(torch.where(small, torch.ones_like(s2), s2))
    th_big = torch.atan2(s, c)
    ratio = torch.where(small, 1 + s2 / 6, th_big / s)
    w_small = v * ratio[..., None]
    th = torch.atan2(torch.sqrt(s2.clamp_min(_TINY * _TINY)), c)
    B = 0.5 * (R + R.transpose(-1, -2)) - c[..., None, None] * _eye_t(R)
    j = torch.argmax(torch.diagonal(B, dim1=-2, dim2=-1), dim=-1)
    col = torch.gather(B, -1, j[..., None, None].expand(*B.shape[:-1], 1))[..., 0]
    axis = _normalize_t(col)
    sign = torch.where(torch.sum(axis * v, dim=-1) < 0, -1.0, 1.0).to(R.dtype)
    w_large = axis * (sign * th)[..., None]
    return torch.where((c < 0)[..., None], w_large, w_small)


def make_pose_t(p: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """Torch twin of :func:`make_pose` (built by concatenation so it stays differentiable)."""
    _check_last(p, (3,), "make_pose_t p")
    _check_last(R, (3, 3), "make_pose_t R")
    batch = torch.broadcast_shapes(p.shape[:-1], R.shape[:-2])
    R = R.expand(*batch, 3, 3)
    p = p.expand(*batch, 3)
    top = torch.cat([R, p[..., None]], dim=-1)
    bottom = torch.zeros(*batch, 1, 4, dtype=top.dtype, device=top.device)
    bottom[..., 0, 3] = 1
    return torch.cat([top, bottom], dim=-2)


def vec9_to_pose_t(v: torch.Tensor) -> torch.Tensor:
    """Torch twin of :func:`vec9_to_pose`."""
    _check_last(v, (9,), "vec9_to_pose_t")
    return make_pose_t(v[..., :3], rot6d_to_mat_t(v[..., 3:]))


def slerp_t(R0: torch.Tensor, R1: torch.Tensor, s: float | torch.Tensor) -> torch.Tensor:
    """Torch twin of :func:`slerp`."""
    s = torch.as_tensor(s, dtype=R0.dtype, device=R0.device)
    w = so3_log_t(R0.transpose(-1, -2) @ R1)
    return R0 @ so3_exp_t(s[..., None] * w)


def rotation_error_t(R: torch.Tensor, R_ref: torch.Tensor) -> torch.Tensor:
    """Torch twin of :func:`rotation_error`."""
    M = R_ref.transpose(-1, -2) @ R
    return 0.5 * vee_t(M - M.transpose(-1, -2))
