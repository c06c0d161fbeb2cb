"""The MPC's condensed QP built in numpy, step by step: the twin of ``MPCProblem``'s one
compiled construction (``mpc_kernels.problem``), checked in ``tests/test_mpc.py``."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from umiable_bench import geometry as geo
from umiable_bench.embodiments.uam.mpc import NR, NU, NX, MPCProblem
from umiable_bench.embodiments.uam.model import State


def _condense(A, B, c, C, w, N, blk, n):
    """The prediction's drift ``s_k = sum_(i<=k) A^i c``, the stacked residual matrix
    ``M_k = sum_(i<=k) C A^(k-i) B`` (into input block ``i // blk``'s columns) and the
    Gauss-Newton Hessian ``sum_k M_k^T diag(w) M_k``, by plain matrix products."""
    nu = B.shape[1]
    AB, s = [B], [c]
    for _ in range(1, N):
        AB.append(A @ AB[-1])
        s.append(A @ s[-1] + c)
    M = np.zeros((N, C.shape[0], n))
    for k in range(N):
        for i in range(k + 1):
            j0 = (i // blk) * nu
            M[k, :, j0:j0 + nu] += C @ AB[k - i]
    H = sum(M[k].T @ (w[:, None] * M[k]) for k in range(N))
    return np.array(s), M, H


def mpc_problem(dyn, arm, x, config, theta_ref, u_lb, u_ub) -> SimpleNamespace:
    """The problem's arrays (``u_bar``, ``H``, ``g_fixed``, ``M_ee``, ``G_ee``, ``w_ee``,
    ``r_ee_drift``, ``p_ee``, ``R_ee``, ``lb``, ``ub``) from the measured state ``x``, with
    ``reference_residuals`` and ``linear_term`` as ``MPCProblem`` has them."""
    p = SimpleNamespace(N=config.horizon, dt=config.dt, config=config)
    N, dt = config.horizon, config.dt
    R = x.R[0]
    u_bar = np.concatenate([dyn.hover_wrench(x.R)[0], x.th[0]])
    A, B, c, _ = dyn.linearize(x, u_bar[None], dt)
    # residual rows per knot, linear in the knot's state error: EE pose (Gauss-Newton,
    # e_R's Jacobian ~ identity), body velocity, joint angles, airframe tilt
    a, R_a, J_a = arm.fk_jacobian(x.th)
    a, R_a, J_a = a[0], R_a[0], J_a[0]
    C = np.zeros((NR, NX))
    C[:3, 0:3] = np.eye(3)
    C[:3, 3:6] = -R @ geo.skew(a)
    C[:3, 12:16] = R @ J_a[:3]
    C[3:6, 3:6] = R_a.T
    C[3:6, 12:16] = R_a.T @ J_a[3:]
    C[6:16, 6:16] = np.eye(10)
    # tilt: x, y of the world's up axis in the body frame; R -> R exp([dphi]) moves it by
    # z_b x dphi
    z_b = R[2]
    C[16:18, 3:6] = geo.skew(z_b)[:2]
    w_row, w_u = MPCProblem.weights(config)
    # condensed prediction dx_k = S_k du + s_k and residuals M_k du + C s_k + r_const
    nb = config.n_inputs
    n = nb * NU
    s, M, H = _condense(A, B, c, C, w_row, N, config.input_block, n)
    p.p_ee = x.p[0] + R @ a
    p.R_ee = R @ R_a
    p.M_ee = M[:, :6].reshape(6 * N, n)  # ee residual per input change
    r_off = s @ C.T  # (N, 18): the residuals' drift
    p.r_ee_drift = r_off[:, :6]
    r_off[:, 6:12] += np.concatenate([x.v[0], x.w[0]])
    r_off[:, 12:16] += x.th[0] - theta_ref
    r_off[:, 16:18] += z_b[:2]
    p.w_ee = np.tile(w_row[:6], N)
    H[np.diag_indices_from(H)] += np.tile(w_u, nb)
    p.H = 0.5 * (H + H.T)
    M_rest = M[:, 6:].reshape(-1, n)
    p.g_fixed = M_rest.T @ (np.tile(w_row[6:], N) * r_off[:, 6:].reshape(-1))
    p.G_ee = (p.w_ee[:, None] * p.M_ee).T  # g = g_fixed + G_ee @ r_ee0(ref)
    p.lb = np.tile(u_lb - u_bar, nb)
    p.ub = np.tile(u_ub - u_bar, nb)
    p.u_bar = u_bar
    p.reference_residuals = lambda p_ref, R_ref: (np.concatenate(
        [p.p_ee[None, None] - p_ref, geo.rotation_error(np.broadcast_to(p.R_ee, R_ref.shape), R_ref)], axis=-1)
        + p.r_ee_drift[None])
    p.linear_term = lambda r_ee0: p.g_fixed[None] + r_ee0.reshape(r_ee0.shape[0], -1) @ p.G_ee.T
    return p


def measured_state(uam, data) -> State:
    """The UAM's MPC state read from MuJoCo's in numpy: base position, rotation, the locked
    velocity in the body frame (MuJoCo's free joint has the linear one in the world frame; the
    arm's joint rates through ``Y^-1 M_ba`` of Pinocchio's CRBA at the arm's angles), arm angles
    and the rotors' wrench."""
    import pinocchio as pin

    qa, da = uam.base_qadr, uam.base_dadr
    R = geo.quat_to_mat(data.qpos[qa + 3:qa + 7])
    theta = data.qpos[uam.arm_qadr]
    dyn = uam.dyn
    q = pin.neutral(dyn.model)
    q[dyn.arm_idx_q] = theta
    M = pin.crba(dyn.model, dyn.model.createData(), q)
    M = np.triu(M) + np.triu(M, 1).T
    nu = np.concatenate([R.T @ data.qvel[da:da + 3], data.qvel[da + 3:da + 6]])
    nu_l = nu + np.linalg.solve(M[:6, :6], M[:6, dyn.arm_idx_v] @ data.qvel[uam.arm_dadr])
    return State(data.qpos[qa:qa + 3][None].copy(), R[None], nu_l[None, :3], nu_l[None, 3:],
                 theta[None].copy(), data.act[uam.wrench_actadr][None].copy())
