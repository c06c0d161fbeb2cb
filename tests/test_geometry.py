"""Tests for umiable_bench.geometry (numpy and torch SO(3)/SE(3) helpers)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from umiable_bench import geometry as g
from umiable_bench.actions import validate_rot6d
from oracles import geometry_t as gt


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    return axis / np.linalg.norm(axis) * angle


def _is_rotation(R: np.ndarray, atol: float = 1e-9) -> bool:
    eye = np.broadcast_to(np.eye(3), R.shape)
    return bool(np.allclose(np.swapaxes(R, -1, -2) @ R, eye, atol=atol)
                and np.allclose(np.linalg.det(R), 1.0, atol=atol))


def _angle_between(R0: np.ndarray, R1: np.ndarray) -> np.ndarray:
    return np.linalg.norm(g.so3_log(np.swapaxes(R0, -1, -2) @ R1), axis=-1)


# ---------------------------------------------------------------- quaternions

def test_quat_mat_round_trip(rng):
    R = g.random_rotation(rng, size=(5, 7))
    assert R.shape == (5, 7, 3, 3) and _is_rotation(R)
    q = g.mat_to_quat(R)
    assert q.shape == (5, 7, 4)
    assert np.all(q[..., 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(g.quat_to_mat(q), R, atol=1e-12)


def test_mat_to_quat_each_shepperd_branch():
    # Rotations by ~pi about each axis force the x/y/z branches; identity the w branch.
    for w in ([0, 0, 0], [np.pi, 0, 0], [0, np.pi, 0], [0, 0, np.pi],
              [3.1, 0.1, 0.0], [0.0, 3.0, -0.5]):
        R = g.so3_exp(np.array(w, dtype=float))
        np.testing.assert_allclose(g.quat_to_mat(g.mat_to_quat(R)), R, atol=1e-12)


def test_quat_known_values_and_mujoco_agreement():
    # 90 degrees about z in wxyz.
    q = np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    np.testing.assert_allclose(g.quat_to_mat(q), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    mujoco = pytest.importorskip("mujoco")
    rng = np.random.default_rng(3)
    for _ in range(5):
        q = rng.standard_normal(4)
        q /= np.linalg.norm(q)
        m = np.zeros(9)
        mujoco.mju_quat2Mat(m, q)
        np.testing.assert_allclose(g.quat_to_mat(q), m.reshape(3, 3), atol=1e-12)


def test_quat_mul_matches_matrix_product(rng):
    q1, q2 = g.mat_to_quat(g.random_rotation(rng, 4)), g.mat_to_quat(g.random_rotation(rng, 4))
    np.testing.assert_allclose(g.quat_to_mat(g.quat_mul(q1, q2)),
                               g.quat_to_mat(q1) @ g.quat_to_mat(q2), atol=1e-12)
    ident = g.quat_mul(q1, g.quat_conj(q1))
    np.testing.assert_allclose(ident, np.tile([1.0, 0, 0, 0], (4, 1)), atol=1e-12)


# ---------------------------------------------------------------- rot6d

def test_rot6d_round_trip(rng):
    R = g.random_rotation(rng, size=10)
    d6 = g.mat_to_rot6d(R)
    assert d6.shape == (10, 6)
    np.testing.assert_allclose(d6[:, :3], R[:, :, 0])  # x-axis image first
    np.testing.assert_allclose(g.rot6d_to_mat(d6), R, atol=1e-12)


def test_rot6d_orthonormalises_noisy_input(rng):
    R = g.random_rotation(rng, size=20)
    d6 = g.mat_to_rot6d(R) * 1.7 + 0.01 * rng.standard_normal((20, 6))
    R2 = g.rot6d_to_mat(d6)
    assert _is_rotation(R2)
    # Gram-Schmidt keeps the direction of the first column exactly.
    c0 = d6[:, :3] / np.linalg.norm(d6[:, :3], axis=-1, keepdims=True)
    np.testing.assert_allclose(R2[:, :, 0], c0, atol=1e-12)
    assert np.max(_angle_between(R, R2)) < 0.05


def test_validate_rot6d_rejects_zero_column():
    bad = np.array([[1.0, 0, 0, 0, 1, 0], [0.0, 0, 0, 0, 1, 0]])
    with pytest.raises(ValueError, match=r"rot6d\[1\].*c0.*norm") as exc:
        validate_rot6d(bad)
    assert "0.0, 0.0, 0.0, 0.0, 1.0, 0.0" in str(exc.value)
    with pytest.raises(ValueError, match="c1"):
        validate_rot6d(np.array([1.0, 0, 0, 0, 0, 0]))


def test_validate_rot6d_rejects_parallel_columns():
    with pytest.raises(ValueError, match="parallel") as exc:
        validate_rot6d(np.array([0.0, 2.0, 0, 0, -3.0, 1e-5]))
    assert "2.0" in str(exc.value) and "-3.0" in str(exc.value)
    with pytest.raises(ValueError, match="non-finite"):
        validate_rot6d(np.array([np.nan, 0, 0, 0, 1, 0]))


def test_validate_rot6d_accepts_slightly_non_orthonormal():
    d6 = np.array([1.02, 0.03, -0.01, 0.05, 0.97, 0.02])
    validate_rot6d(d6)  # must not raise
    validate_rot6d(np.tile(d6, (3, 2, 1)))
    assert _is_rotation(g.rot6d_to_mat(d6))


# ---------------------------------------------------------------- exp / log

@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-8, 1e-5, 1e-3, 0.5, np.pi / 2, 2.0, 3.0,
                                   np.pi - 1e-3, np.pi - 1e-6, np.pi - 1e-9, np.pi])
def test_exp_log_round_trip(angle, rng):
    for _ in range(5):
        w = _axis_angle(rng.standard_normal(3), angle)
        R = g.so3_exp(w)
        assert _is_rotation(R, atol=1e-12)
        w2 = g.so3_log(R)
        if angle > np.pi - 1e-6:
            # Near pi, w and -w describe (almost) the same rotation: compare rotations.
            np.testing.assert_allclose(np.linalg.norm(w2), angle, atol=1e-6)
            np.testing.assert_allclose(g.so3_exp(w2), R, atol=1e-9)
        else:
            np.testing.assert_allclose(w2, w, atol=1e-10, rtol=1e-9)


def test_log_exp_round_trip_random(rng):
    R = g.random_rotation(rng, size=200)
    np.testing.assert_allclose(g.so3_exp(g.so3_log(R)), R, atol=1e-10)
    assert np.all(np.linalg.norm(g.so3_log(R), axis=-1) <= np.pi + 1e-12)


def test_log_exact_pi_rotations():
    for axis in np.eye(3):
        R = 2 * np.outer(axis, axis) - np.eye(3)  # rotation by pi about axis
        w = g.so3_log(R)
        np.testing.assert_allclose(np.abs(w), np.pi * axis, atol=1e-12)


def test_skew_vee(rng):
    a, b = rng.standard_normal((2, 4, 3))
    np.testing.assert_allclose((g.skew(a) @ b[..., None])[..., 0], np.cross(a, b), atol=1e-12)
    np.testing.assert_allclose(g.vee(g.skew(a)), a)


def test_float32_preserved(rng):
    R = g.random_rotation(rng, 3).astype(np.float32)
    assert g.mat_to_quat(R).dtype == np.float32
    assert g.so3_log(R).dtype == np.float32
    assert g.so3_exp(g.so3_log(R)).dtype == np.float32
    assert g.rot6d_to_mat(g.mat_to_rot6d(R)).dtype == np.float32


# ---------------------------------------------------------------- poses

def test_pose_helpers(rng):
    R = g.random_rotation(rng, 6)
    p = rng.standard_normal((6, 3))
    T = g.make_pose(p, R)
    assert T.shape == (6, 4, 4)
    np.testing.assert_allclose(g.pose_inv(T), np.linalg.inv(T), atol=1e-12)
    np.testing.assert_allclose(g.pose_inv(T) @ T, np.broadcast_to(np.eye(4), T.shape), atol=1e-12)
    p2, q2 = g.pose_to_pq(T)
    np.testing.assert_allclose(g.pq_to_pose(p2, q2), T, atol=1e-12)
    v = g.pose_to_vec9(T)
    assert v.shape == (6, 9)
    np.testing.assert_allclose(g.vec9_to_pose(v), T, atol=1e-12)
    T_a, T_b = T[:3], T[3:]
    rel = g.relative_pose(T_a, T_b)
    np.testing.assert_allclose(T_a @ rel, T_b, atol=1e-12)
    # Broadcast one position over many rotations.
    assert g.make_pose(np.zeros(3), R).shape == (6, 4, 4)


# ---------------------------------------------------------------- slerp

def test_slerp_endpoints_and_midpoint(rng):
    R0, R1 = g.random_rotation(rng, 8), g.random_rotation(rng, 8)
    np.testing.assert_allclose(g.slerp(R0, R1, 0.0), R0, atol=1e-10)
    np.testing.assert_allclose(g.slerp(R0, R1, 1.0), R1, atol=1e-10)
    mid = g.slerp(R0, R1, 0.5)
    total = _angle_between(R0, R1)
    np.testing.assert_allclose(_angle_between(R0, mid), total / 2, atol=1e-10)
    np.testing.assert_allclose(_angle_between(mid, R1), total / 2, atol=1e-10)


def test_slerp_batched_s(rng):
    R0, R1 = g.random_rotation(rng), g.random_rotation(rng)
    s = np.linspace(0, 1, 11)
    Rs = g.slerp(R0, R1, s)
    assert Rs.shape == (11, 3, 3)
    np.testing.assert_allclose(_angle_between(np.broadcast_to(R0, Rs.shape), Rs),
                               s * _angle_between(R0, R1), atol=1e-10)


def test_slerp_takes_the_short_way_through_wide_angles(rng):
    # relative angles up to pi - 1e-3: the midpoint halves the geodesic, whichever sign the
    # quaternions come with
    axis = rng.standard_normal((6, 3))
    R0 = g.random_rotation(rng, 6)
    for angle in (1e-9, 1e-4, 2.0, 3.0, np.pi - 1e-3):
        R1 = R0 @ g.so3_exp(_axis_angle(axis[0], angle))
        mid = g.slerp(R0, R1, 0.5)
        np.testing.assert_allclose(_angle_between(R0, mid), angle / 2, atol=1e-9)
        np.testing.assert_allclose(_angle_between(mid, R1), angle / 2, atol=1e-9)
        assert _is_rotation(mid, atol=1e-12)


def test_slerp_quat_is_the_quaternion_form(rng):
    R0, R1 = g.random_rotation(rng, 10), g.random_rotation(rng, 10)
    q0, q1 = g.mat_to_quat(R0), g.mat_to_quat(R1)
    q1 = np.where(np.sum(q0 * q1, axis=-1, keepdims=True) < 0, -q1, q1)
    s = rng.uniform(0, 1, 10)
    q = g.slerp_quat(q0, q1, s)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(g.quat_to_mat(q), g.slerp(R0, R1, s), atol=1e-12)
    # equal quaternions (the small-angle branch) give themselves
    np.testing.assert_allclose(g.slerp_quat(q0, q0, s), q0, atol=1e-15)


def test_interpolate_pose(rng):
    T0 = g.make_pose(np.zeros(3), g.random_rotation(rng))
    T1 = g.make_pose(np.array([2.0, -4.0, 6.0]), g.random_rotation(rng))
    Tm = g.interpolate_pose(T0, T1, 0.5)
    np.testing.assert_allclose(Tm[:3, 3], [1.0, -2.0, 3.0])
    np.testing.assert_allclose(Tm[:3, :3], g.slerp(T0[:3, :3], T1[:3, :3], 0.5))
    assert g.interpolate_pose(T0, T1, np.array([0.0, 1.0])).shape == (2, 4, 4)
    np.testing.assert_allclose(g.interpolate_pose(T0, T1, 1.0), T1, atol=1e-10)


# ---------------------------------------------------------------- rotation error

def test_rotation_error_small_angle_is_rotation_vector(rng):
    R_ref = g.random_rotation(rng)
    w = np.array([1e-3, -2e-3, 5e-4])
    R = R_ref @ g.so3_exp(w)
    np.testing.assert_allclose(g.rotation_error(R, R_ref), w, atol=1e-8)
    np.testing.assert_allclose(g.rotation_error(R_ref, R_ref), 0.0, atol=1e-15)
    # Exact form: sin(angle) * axis of R_ref^T R.
    w = _axis_angle([1, 2, 3], 1.0)
    np.testing.assert_allclose(g.rotation_error(g.so3_exp(w), np.eye(3)),
                               np.sin(1.0) * w / np.linalg.norm(w), atol=1e-12)


# ---------------------------------------------------------------- torch

@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_torch_matches_numpy(rng, dtype):
    tol = 1e-5 if dtype == torch.float32 else 1e-11
    R = g.random_rotation(rng, (4, 5))
    Rb = g.random_rotation(rng, (4, 5))
    p = rng.standard_normal((4, 5, 3))
    T = g.make_pose(p, R)
    t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=dtype)  # noqa: E731
    d6 = g.mat_to_rot6d(R) + 0.05 * rng.standard_normal((4, 5, 6))
    w = g.so3_log(R)
    v9 = g.pose_to_vec9(T) + 0.05 * rng.standard_normal((4, 5, 9))
    cases = [
        (gt.rot6d_to_mat_t(t(d6)), g.rot6d_to_mat(d6)),
        (gt.so3_log_t(t(R)), w),
        (gt.so3_exp_t(t(w)), g.so3_exp(w)),
        (gt.skew_t(t(p)), g.skew(p)),
        (gt.vee_t(gt.skew_t(t(p))), p),
        (gt.make_pose_t(t(p), t(R)), T),
        (gt.vec9_to_pose_t(t(v9)), g.vec9_to_pose(v9)),
        (gt.slerp_t(t(R), t(Rb), 0.3), g.slerp(R, Rb, 0.3)),
        (gt.slerp_t(t(R), t(Rb), t(np.linspace(0, 1, 5))), g.slerp(R, Rb, np.linspace(0, 1, 5))),
        (gt.rotation_error_t(t(R), t(Rb)), g.rotation_error(R, Rb)),
    ]
    for i, (got, want) in enumerate(cases):
        assert got.dtype == dtype, i
        np.testing.assert_allclose(got.numpy(), want, atol=tol, rtol=tol, err_msg=f"case {i}")


def test_torch_log_near_zero_and_pi():
    for angle in (0.0, 1e-6, np.pi - 1e-7, np.pi):
        w = torch.tensor(_axis_angle([0.3, -1.0, 0.5], angle))
        R = gt.so3_exp_t(w)
        w2 = gt.so3_log_t(R)
        np.testing.assert_allclose(gt.so3_exp_t(w2).numpy(), R.numpy(), atol=1e-9)


def test_torch_gradcheck_rot6d_to_mat():
    gen = torch.Generator().manual_seed(0)
    d6 = torch.randn(2, 3, 6, dtype=torch.float64, generator=gen, requires_grad=True)
    assert torch.autograd.gradcheck(gt.rot6d_to_mat_t, (d6,))


def test_torch_gradcheck_rotation_error():
    gen = torch.Generator().manual_seed(1)
    R = gt.rot6d_to_mat_t(torch.randn(4, 6, dtype=torch.float64, generator=gen)).requires_grad_()
    R_ref = gt.rot6d_to_mat_t(torch.randn(4, 6, dtype=torch.float64, generator=gen)).requires_grad_()
    assert torch.autograd.gradcheck(gt.rotation_error_t, (R, R_ref))
    # Through the rot6d parameterisation, as a policy loss would use it.
    d6 = torch.randn(4, 6, dtype=torch.float64, generator=gen, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: gt.rotation_error_t(gt.rot6d_to_mat_t(x), R_ref.detach()), (d6,))


def test_torch_exp_log_gradients_finite_at_special_points():
    for angle in (0.0, 1e-9, 0.7, np.pi - 1e-4):
        w = torch.tensor(_axis_angle([1.0, 2.0, -0.5], angle), requires_grad=True)
        gt.so3_exp_t(w).sum().backward()
        assert torch.all(torch.isfinite(w.grad))
    R = torch.eye(3, dtype=torch.float64, requires_grad=True)
    gt.so3_log_t(R).sum().backward()
    assert torch.all(torch.isfinite(R.grad))
    R = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64)).requires_grad_()
    gt.so3_log_t(R).sum().backward()
    assert torch.all(torch.isfinite(R.grad))
    w = torch.tensor([0.3, -0.2, 0.1], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: gt.so3_log_t(gt.so3_exp_t(x)), (w,))


def test_torch_float32_batch_shapes():
    d6 = torch.randn(2, 3, 4, 6)
    R = gt.rot6d_to_mat_t(d6)
    assert R.shape == (2, 3, 4, 3, 3) and R.dtype == torch.float32
    eye = torch.eye(3).expand_as(R)
    # float32: a few ulp from the kernels (1.2e-6 measured); a non-orthonormal result is off by 1e-2 or more
    torch.testing.assert_close(R.transpose(-1, -2) @ R, eye, atol=1e-4, rtol=0)


# ---------------------------------------------------------------- the wrappers' overhead removed
def _old_normalize(v):
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, 1e-12)


def _old_quat_to_mat(q):
    w, x, y, z = np.moveaxis(_old_normalize(q), -1, 0)
    rows = [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def _old_mat_to_quat(R):
    r00, r01, r02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    r10, r11, r12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    r20, r21, r22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    d_w, d_x = 1 + r00 + r11 + r22, 1 + r00 - r11 - r22
    d_y, d_z = 1 - r00 + r11 - r22, 1 - r00 - r11 + r22
    cw = np.stack([d_w, r21 - r12, r02 - r20, r10 - r01], axis=-1)
    cx = np.stack([r21 - r12, d_x, r01 + r10, r02 + r20], axis=-1)
    cy = np.stack([r02 - r20, r01 + r10, d_y, r12 + r21], axis=-1)
    cz = np.stack([r10 - r01, r02 + r20, r12 + r21, d_z], axis=-1)
    dens, cands = np.stack([d_w, d_x, d_y, d_z], axis=-1), np.stack([cw, cx, cy, cz], axis=-2)
    idx = np.argmax(dens, axis=-1)[..., None, None]
    q = _old_normalize(np.take_along_axis(cands, idx, axis=-2)[..., 0, :])
    return np.where(q[..., :1] < 0, -q, q)


def _old_rot6d_to_mat(d6):
    c0 = _old_normalize(d6[..., :3])
    b = d6[..., 3:]
    c1 = _old_normalize(b - np.sum(c0 * b, axis=-1, keepdims=True) * c0)
    return np.stack([c0, c1, np.cross(c0, c1)], axis=-1)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("shape", [(), (1,), (7,), (3, 5)])
def test_the_leaner_rotation_conversions_give_the_same_bits(dtype, shape):
    """quat_to_mat, mat_to_quat, rot6d_to_mat, slerp_quat and the normalisation written without
    np.stack's, np.cross's, np.clip's and np.linalg.norm's wrappers: the same elementwise operations and reductions,
    so the same bits as the code they replaced (kept here), on random and on near-degenerate
    rotations (each of Shepperd's four candidates chosen), in both float types."""
    rng = np.random.default_rng(7)
    for trial in range(20):
        q = rng.normal(size=shape + (4,)).astype(dtype)
        if trial % 4:  # near a half turn about an axis: the x, y or z candidate wins
            q[..., 0] *= 1e-3
            q[..., trial % 4] *= 30.0
        np.testing.assert_array_equal(g.quat_to_mat(q), _old_quat_to_mat(q))
        assert g.quat_to_mat(q).dtype == _old_quat_to_mat(q).dtype
        R = _old_quat_to_mat(q)
        np.testing.assert_array_equal(g.mat_to_quat(R), _old_mat_to_quat(R))
        assert g.mat_to_quat(R).dtype == _old_mat_to_quat(R).dtype
        v = rng.normal(size=shape + (3,)).astype(dtype)
        np.testing.assert_array_equal(g._normalize(v), _old_normalize(v))
        d6 = rng.normal(size=shape + (6,)).astype(dtype)
        np.testing.assert_array_equal(g.rot6d_to_mat(d6), _old_rot6d_to_mat(d6))
        assert g.rot6d_to_mat(d6).dtype == _old_rot6d_to_mat(d6).dtype
        # slerp_quat's clip of the dot product, as minimum(maximum(.)): np.clip's values, the
        # bounds, beyond them, signed zeros and NaN included
        x = np.concatenate([rng.uniform(-1.5, 1.5, 50), [-1.0, 1.0, -0.0, 0.0, np.nan, np.inf, -np.inf]]).astype(dtype)
        np.testing.assert_array_equal(np.minimum(np.maximum(x, -1.0), 1.0), np.clip(x, -1.0, 1.0))
        assert np.array_equal(np.signbit(np.minimum(np.maximum(x, -1.0), 1.0)), np.signbit(np.clip(x, -1.0, 1.0)))
