"""The compiled SO(3) and small-QP helpers on the IK and MPC hot paths agree with
umiable_bench.geometry and with ProxSuite."""
import numpy as np
import pytest

from umiable_bench import geometry as geo
from umiable_bench.embodiments import ik_kernels as kern
from umiable_bench.embodiments.uam_model import cross


@pytest.mark.parametrize("max_angle", [0.3, np.pi * 0.999])
def test_rotation_log_matches_geometry_including_wide_angles(max_angle):
    rng = np.random.default_rng(0)
    w = rng.normal(size=(64, 3))
    w *= rng.uniform(0, max_angle, (64, 1)) / np.linalg.norm(w, axis=1, keepdims=True)
    w[0] = 0.0
    w[1] = [1e-9, 0, 0]
    w[2] = [0.0, 0.0, np.pi - 1e-7]
    R = geo.so3_exp(w)
    out = np.empty(3)
    for b in range(64):
        kern.so3_log(R[b], out)
        np.testing.assert_allclose(out, geo.so3_log(R[b][None])[0], atol=1e-9)


def test_left_jacobian_inverse_is_the_first_order_log_correction():
    rng = np.random.default_rng(3)
    for phi in [rng.normal(size=3) * 0.7, np.array([1e-6, 0, 0]), np.zeros(3)]:
        eta = rng.normal(size=3) * 1e-7
        Jl = np.empty((3, 3))
        kern._left_jacobian_inverse(phi, Jl)
        lhs = geo.so3_log((geo.so3_exp(eta[None]) @ geo.so3_exp(phi[None])))[0]
        np.testing.assert_allclose(lhs, phi + Jl @ eta, atol=1e-12)


def test_cross_matches():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(2, 32, 3))
    np.testing.assert_allclose(cross(a, b), np.cross(a, b), atol=1e-12)


def test_small_box_qp_and_its_vjp_match_the_reference_solver():
    from umiable_bench.embodiments import box_qp

    rng = np.random.default_rng(4)
    B, n = 64, 6
    A = rng.normal(size=(B, n, n))
    H = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(n)
    g = rng.normal(size=(B, n)) * 3
    lo, hi = -rng.uniform(0.05, 1, (B, n)), rng.uniform(0.05, 1, (B, n))
    ref = box_qp.solve_box_qp(H, g, lo, hi)
    x, ok = np.empty((B, n)), np.empty(B, dtype=bool)
    act = np.zeros((B, n), dtype=np.int64)
    kern.solve_batch(H, g, lo, hi, act, False, x, ok)
    assert ok.all() and (act != 0).any()
    np.testing.assert_allclose(x, ref.x, atol=1e-12)
    np.testing.assert_array_equal(act, ref.active)
    xb = rng.normal(size=(B, n))
    gb_ref, bb_ref = ref.vjp(xb)
    gb, bb = np.empty(n), np.empty(n)
    for b in range(B):
        kern.box_qp_vjp(H[b], act[b], xb[b], gb, bb)
        np.testing.assert_allclose(gb, gb_ref[b], atol=1e-10)
        np.testing.assert_allclose(bb, bb_ref[b], atol=1e-10)
