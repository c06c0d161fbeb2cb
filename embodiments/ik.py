"""Velocity-limited differential IK as a box QP, its rollout (paper Eq. 5-6) and the exact
gradient of the rollout's tracking cost.

One IK step from configuration ``q`` toward the reference pose ``(p_ref, R_ref)``:

    e   = [p_ref - x(q);  log(R_ref R(q)^T)]                 (world-frame pose error)
    dq* = argmin  0.5 |J dq - e|^2_W + 0.5 lambda |dq|^2 + 0.5 mu |q + dq - q_posture|^2
          s.t.    max(-qd_max dt, q_min - q) <= dq <= min(qd_max dt, q_max - q)

``lambda`` is the damping that keeps the step well posed at singularities and for unreachable
references (the QP then returns the best feasible step), ``mu`` an optional posture
regulariser. The controller runs it at 50 Hz; the tracking cost rolls it over the 16
waypoints at their 0.1 s spacing from the measured configuration and sums
``|x(q_t) - p_ref_t|^2 + w_R |e_R(q_t)|^2`` with the paper's ``e_R``.

The ``exact`` gradient differentiates the whole rollout: the QP's active-set sensitivity at
every step (:meth:`BoxQPSolution.vjp`), the Jacobian's own derivative
(:func:`jacobian_derivative`), the SO(3) log's Jacobians, and the joint-limit bounds that move
with ``q``. It is exact wherever the active sets do not change (the cost is piecewise smooth
in the reference; at a change of active set the one-sided derivatives differ).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from umiable_bench import geometry as geo
from umiable_bench.embodiments.box_qp import FREE, BoxQPSolution, ProxsuiteBoxQP, polish, solve_box_qp
from umiable_bench.embodiments.kinematics import PinocchioArm, jacobian_derivative


@dataclass(frozen=True)
class IKConfig:
    position_weight: float = 1.0
    rotation_weight: float = 0.3  # QP weight on the rotation error (rad vs m)
    damping: float = 1e-4
    posture_weight: float = 0.0
    cost_rotation_weight: float = 0.1  # w_R of the tracking cost


def rotation_log(M: np.ndarray) -> np.ndarray:
    """``log(M)`` of rotations ``(B, 3, 3)``: a lean formula for angles below pi/2 (every
    tracking step in practice) and the robust :func:`geometry.so3_log` for the rest."""
    v = 0.5 * np.stack([M[:, 2, 1] - M[:, 1, 2], M[:, 0, 2] - M[:, 2, 0], M[:, 1, 0] - M[:, 0, 1]], -1)
    c = 0.5 * (M[:, 0, 0] + M[:, 1, 1] + M[:, 2, 2] - 1.0)
    s2 = np.einsum("bi,bi->b", v, v)
    s = np.sqrt(s2)
    ratio = np.where(s2 < 1e-12, 1.0 + s2 / 6.0, np.arctan2(s, c) / np.maximum(s, 1e-300))
    out = v * ratio[:, None]
    wide = c < 0.0
    if wide.any():
        out[wide] = geo.so3_log(M[wide])
    return out


def left_jacobian_inverse(phi: np.ndarray) -> np.ndarray:
    """``J_l^-1(phi)``: ``exp([eta]) exp([phi]) = exp([phi + J_l^-1 eta])`` to first order."""
    th2 = np.sum(phi * phi, axis=-1)
    th = np.sqrt(th2)
    small = th < 1e-4
    ths = np.where(small, 1.0, th)
    coef = np.where(small, 1.0 / 12.0 + th2 / 720.0,
                    1.0 / ths ** 2 - (1.0 + np.cos(ths)) / (2.0 * ths * np.sin(ths)))
    S = geo.skew(phi)
    return np.eye(3) - 0.5 * S + coef[..., None, None] * (S @ S)


def skew_pairing(M: np.ndarray) -> np.ndarray:
    """``a(M)`` with ``<M, [w]x> = w . a(M)`` (Frobenius pairing with a skew matrix)."""
    return geo.vee(M - np.swapaxes(M, -1, -2))


@dataclass
class _Step:
    q: np.ndarray
    J: np.ndarray
    e: np.ndarray
    phi: np.ndarray
    R_ref: np.ndarray
    dq: np.ndarray
    sol: BoxQPSolution
    limit_lo: np.ndarray  # the lower bound in force is the joint limit (it moves with q)
    limit_hi: np.ndarray


@dataclass
class RolloutTape:
    steps: list[_Step] = field(default_factory=list)
    J_next: list[np.ndarray] = field(default_factory=list)  # J(q_t), t = 1..H
    R_next: list[np.ndarray] = field(default_factory=list)
    active_fraction: float = 0.0


class VelocityLimitedIK:
    """The IK-QP of one arm: a 50 Hz control step and the batched tracking-cost rollout."""

    def __init__(self, arm: PinocchioArm, qd_max: np.ndarray, config: IKConfig | None = None,
                 q_posture: np.ndarray | None = None) -> None:
        self.arm = arm
        self.qd_max = np.asarray(qd_max, dtype=float)
        if self.qd_max.shape != (arm.n,) or np.any(self.qd_max <= 0):
            raise ValueError(f"qd_max must be {arm.n} positive joint speeds, got {qd_max!r}")
        self.config = config or IKConfig()
        c = self.config
        self.W = np.array([c.position_weight] * 3 + [c.rotation_weight] * 3)
        self.q_posture = np.zeros(arm.n) if q_posture is None else np.asarray(q_posture, dtype=float)
        self._proxsuite = ProxsuiteBoxQP(arm.n)
        self._reg = (self.config.damping + self.config.posture_weight) * np.eye(arm.n)

    def reset(self) -> None:
        """Forget the solvers' warm starts (a new episode must not depend on the last one)."""
        self._proxsuite = ProxsuiteBoxQP(self.arm.n)

    # ------------------------------------------------------------------ one step
    def qp_terms(self, q, x, R, J, p_ref, R_ref, dt):
        """Batched QP data of one step; also the error pieces the backward pass needs."""
        c = self.config
        phi = rotation_log(R_ref @ np.swapaxes(R, -1, -2))
        e = np.concatenate([p_ref - x, phi], axis=-1)
        WJ = self.W[None, :, None] * J
        JT = np.swapaxes(J, -1, -2)
        H = JT @ WJ + self._reg
        g = -(JT @ (self.W * e)[..., None])[..., 0]
        if c.posture_weight:
            g = g - c.posture_weight * (self.q_posture - q)
        vel = self.qd_max * dt
        lim_lo, lim_hi = self.arm.lower - q, self.arm.upper - q
        limit_lo, limit_hi = lim_lo > -vel, lim_hi < vel
        lo = np.where(limit_lo, lim_lo, -vel)
        hi = np.where(limit_hi, lim_hi, vel)
        lo = np.minimum(lo, hi)  # a configuration outside its limits may only move back
        return H, g, lo, hi, e, phi, limit_lo, limit_hi

    def control_step(self, q: np.ndarray, p_ref: np.ndarray, R_ref: np.ndarray, dt: float):
        """One 50 Hz step with ProxSuite (warm-started). Returns ``(dq, status)``; on a solver
        failure ``dq = 0`` (hold) and the status says so. Non-finite input is a ``ValueError``:
        it never reaches the solver."""
        for name, v in (("q", q), ("p_ref", p_ref), ("R_ref", R_ref)):
            if not np.all(np.isfinite(v)):
                raise ValueError(f"IK control step got a non-finite {name}: {np.asarray(v).tolist()}")
        x, R, J = self.arm.fk_jacobian(q[None])
        H, g, lo, hi, e, *_ = self.qp_terms(q[None], x, R, J, p_ref[None], R_ref[None], dt)
        raw, ok = self._proxsuite.solve_raw(H, g, lo, hi, slots=[0])
        if not ok[0] or not np.all(np.isfinite(raw)):
            return np.zeros(self.arm.n), {"status": "qp_failed_hold", "error": float(np.linalg.norm(e[0, :3]))}
        # polish ProxSuite's active set: the exact step, independent of the warm start
        guess = np.where(raw <= lo + 1e-7, -1, np.where(raw >= hi - 1e-7, 1, 0))
        x, _, kkt = polish(H, g, lo, hi, guess)
        dq = x[0] if kkt[0] else np.clip(raw[0], lo[0], hi[0])
        saturated = int(np.sum((dq <= lo[0] + 1e-9) | (dq >= hi[0] - 1e-9)))
        return dq, {"status": "ok", "saturated_joints": saturated}

    def solve_pose(self, q_seed: np.ndarray, p_ref: np.ndarray, R_ref: np.ndarray,
                   iters: int = 300, tol: float = 1e-10) -> tuple[np.ndarray, float]:
        """Position IK for resets: iterate the QP without the speed limit (joint limits kept)
        from ``q_seed``. Returns the configuration and the final position error (m)."""
        q = np.array(q_seed, dtype=float)[None]
        err = np.inf
        for _ in range(iters):
            x, R, J = self.arm.fk_jacobian(q)
            H, g, lo, hi, e, *_ = self.qp_terms(q, x, R, J, p_ref[None], R_ref[None], dt=1e3)
            err = float(np.linalg.norm(e[0]))
            if err < tol:
                break
            q = q + solve_box_qp(H, g, lo, hi).x
        return q[0], err

    # ------------------------------------------------------------------ rollout
    def rollout(self, q0: np.ndarray, p_ref: np.ndarray, R_ref: np.ndarray, dt: float,
                solver: str = "active_set"):
        """Roll the IK-QP over ``H`` waypoints from ``q0 (B, n)``: predicted tcp positions
        ``(B, H, 3)`` and rotations ``(B, H, 3, 3)``, and the tape for :meth:`rollout_vjp`."""
        if solver not in ("active_set", "proxsuite"):
            raise ValueError(f"solver {solver!r} is not one of ('active_set', 'proxsuite')")
        B, Hn = p_ref.shape[:2]
        q = np.array(q0, dtype=float)
        x, R, J = self.arm.fk_jacobian(q)
        xs = np.empty((B, Hn, 3))
        Rs = np.empty((B, Hn, 3, 3))
        tape = RolloutTape()
        guess = None
        n_active = 0
        for t in range(Hn):
            H, g, lo, hi, e, phi, limit_lo, limit_hi = self.qp_terms(q, x, R, J, p_ref[:, t], R_ref[:, t], dt)
            if solver == "proxsuite":
                sol = self._proxsuite.solve(H, g, lo, hi, slots=range(1 + t * B, 1 + (t + 1) * B))
            else:
                sol = solve_box_qp(H, g, lo, hi, guess)
            guess = sol.active
            n_active += int(np.sum(sol.active != FREE))
            tape.steps.append(_Step(q, J, e, phi, R_ref[:, t], sol.x, sol, limit_lo, limit_hi))
            q = q + sol.x
            x, R, J = self.arm.fk_jacobian(q)
            xs[:, t], Rs[:, t] = x, R
            tape.J_next.append(J)
            tape.R_next.append(R)
        tape.active_fraction = n_active / (B * Hn * self.arm.n)
        return xs, Rs, tape

    def rollout_vjp(self, tape: RolloutTape, x_bar: np.ndarray, R_bar: np.ndarray):
        """Cotangents of the references ``(p_ref_bar (B,H,3), R_ref_bar (B,H,3,3))`` from those
        of the predicted positions and rotations."""
        c = self.config
        W = self.W
        Hn = len(tape.steps)
        B, n = tape.steps[0].q.shape
        p_bar = np.zeros((B, Hn, 3))
        Rr_bar = np.zeros((B, Hn, 3, 3))
        q_bar = np.zeros((B, n))
        for t in range(Hn - 1, -1, -1):
            Jn, Rn = tape.J_next[t], tape.R_next[t]
            # the cost's pull on q_t through x(q_t) and R(q_t)
            q_bar = q_bar + np.einsum("bij,bi->bj", Jn[:, :3], x_bar[:, t])
            q_bar = q_bar + np.einsum("bij,bi->bj", Jn[:, 3:], skew_pairing(R_bar[:, t] @ np.swapaxes(Rn, -1, -2)))
            s = tape.steps[t]
            # q_t = q_{t-1} + dq*: the QP's sensitivity
            g_bar, b_bar = s.sol.vjp(q_bar)
            y = -g_bar
            WJ = W[None, :, None] * s.J
            WJy = np.einsum("bij,bj->bi", WJ, y)
            WJdq = np.einsum("bij,bj->bi", WJ, s.dq)
            We = W * s.e
            K = jacobian_derivative(np.concatenate([s.J, s.J]), np.concatenate([s.dq, y]))
            K_dq, K_y = K[:B], K[B:]
            qb = q_bar.copy()
            qb += np.einsum("bij,bi->bj", K_dq, -WJy) + np.einsum("bij,bi->bj", K_y, We - WJdq)
            qb += c.posture_weight * g_bar
            # bounds that are joint limits move with q (d(q_min - q)/dq = -1)
            qb -= np.where(s.limit_lo & (s.sol.active == -1), b_bar, 0.0)
            qb -= np.where(s.limit_hi & (s.sol.active == 1), b_bar, 0.0)
            # the error e(q, ref): e_bar = W J y
            e_bar = WJy
            p_bar[:, t] = e_bar[:, :3]
            qb -= np.einsum("bij,bi->bj", s.J[:, :3], e_bar[:, :3])
            Jl_inv = left_jacobian_inverse(s.phi)  # and J_r^-1(phi) = J_l^-1(-phi) = J_l^-1(phi)^T
            er = e_bar[:, 3:]
            qb -= np.einsum("bij,bi->bj", s.J[:, 3:], np.einsum("bji,bi->bj", Jl_inv, er))
            eta_bar = np.einsum("bij,bi->bj", Jl_inv, er)
            Rr_bar[:, t] = 0.5 * geo.skew(eta_bar) @ s.R_ref
            q_bar = qb
        return p_bar, Rr_bar


# ---------------------------------------------------------------------- torch glue
import torch  # noqa: E402


class _IKRollout(torch.autograd.Function):
    """Predicted tcp trajectory of the IK rollout as a differentiable function of the refs."""

    @staticmethod
    def forward(ctx, p_ref, R_ref, ik, q0, dt, solver):
        xs, Rs, tape = ik.rollout(q0, p_ref.detach().cpu().double().numpy(),
                                  R_ref.detach().cpu().double().numpy(), dt, solver)
        ctx.ik, ctx.tape = ik, tape
        return (torch.from_numpy(xs).to(dtype=p_ref.dtype, device=p_ref.device),
                torch.from_numpy(Rs).to(dtype=R_ref.dtype, device=R_ref.device))

    @staticmethod
    def backward(ctx, x_bar, R_bar):
        p_bar, Rr_bar = ctx.ik.rollout_vjp(ctx.tape, x_bar.detach().cpu().double().numpy(),
                                           R_bar.detach().cpu().double().numpy())
        return (torch.from_numpy(p_bar).to(x_bar), torch.from_numpy(Rr_bar).to(R_bar),
                None, None, None, None)


def tracking_cost_from_prediction(x_pred, R_pred, p_ref, R_ref, rotation_weight: float):
    """``sum_t |x_t - p_ref_t|^2 + w_R |e_R(R_t, R_ref_t)|^2`` over the horizon: ``[B]``."""
    e_R = geo.rotation_error_t(R_pred, R_ref)
    return ((x_pred - p_ref) ** 2).sum(dim=(-1, -2)) + rotation_weight * (e_R ** 2).sum(dim=(-1, -2))


def ik_tracking_cost(ik: VelocityLimitedIK, q0: np.ndarray, T_now: np.ndarray, actions: torch.Tensor,
                     dt: float, gradient: str = "exact", solver: str = "active_set") -> torch.Tensor:
    """``L_track`` of relative actions ``[B, H, 10]`` (relative to ``T_now``, the tcp pose in
    the arm's base frame) rolled from joint state ``q0``.

    ``exact``: gradient through the rollout. ``frozen``: the predicted trajectory is held
    fixed, so the gradient is ``2 (ref - pred)`` weighted (the authors' release).
    """
    B = actions.shape[0]
    T_rel = geo.vec9_to_pose_t(actions[..., :9])
    T0 = torch.as_tensor(T_now, dtype=actions.dtype, device=actions.device)
    T_ref = T0 @ T_rel
    p_ref, R_ref = T_ref[..., :3, 3], T_ref[..., :3, :3]
    q0b = np.broadcast_to(np.asarray(q0, dtype=float), (B, ik.arm.n))
    x_pred, R_pred = _IKRollout.apply(p_ref, R_ref, ik, q0b, dt, solver)
    if gradient == "frozen":
        x_pred, R_pred = x_pred.detach(), R_pred.detach()
    elif gradient != "exact":
        raise ValueError(f"gradient mode {gradient!r} is not one of ('exact', 'frozen')")
    return tracking_cost_from_prediction(x_pred, R_pred, p_ref, R_ref, ik.config.cost_rotation_weight)
