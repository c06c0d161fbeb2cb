"""The compiled one-rotation SO(3) helpers (embodiments/so3_kernels.py) agree with
umiable_bench.geometry, including wide angles and the series near zero."""
import numpy as np
import pytest

from umiable_bench import geometry as geo
from umiable_bench.embodiments import so3_kernels as kern


def _rotation_vectors(rng, n, max_angle):
    w = rng.normal(size=(n, 3))
    w *= rng.uniform(0, max_angle, (n, 1)) / np.linalg.norm(w, axis=1, keepdims=True)
    w[0] = 0.0
    w[1] = [1e-9, 0, 0]
    w[2] = [0.0, 0.0, np.pi - 1e-7]
    w[3] = [2e-6, -1e-6, 3e-7]  # just above the exp's series threshold (angle^2 = 5e-12 > 1e-12)
    w[4] = [4e-7, 0.0, -6e-7]  # just below it (5e-13)
    return w


@pytest.mark.parametrize("max_angle", [0.3, np.pi * 0.999])
def test_log_matches_geometry_including_wide_angles(max_angle):
    w = _rotation_vectors(np.random.default_rng(0), 64, max_angle)
    R = geo.so3_exp(w)
    out = np.empty(3)
    for b in range(64):
        kern.so3_log(R[b], out)
        np.testing.assert_allclose(out, geo.so3_log(R[b][None])[0], atol=1e-9)


@pytest.mark.parametrize("max_angle", [0.3, np.pi * 0.999])
def test_exp_matches_geometry_and_inverts_the_log(max_angle):
    w = _rotation_vectors(np.random.default_rng(1), 64, max_angle)
    E, back = np.empty((3, 3)), np.empty(3)
    for b in range(64):
        kern.so3_exp(w[b, 0], w[b, 1], w[b, 2], E)
        np.testing.assert_allclose(E, geo.so3_exp(w[b]), atol=1e-14)
        kern.so3_log(E, back)
        np.testing.assert_allclose(back, w[b], atol=1e-7 if np.linalg.norm(w[b]) > 3.1 else 1e-12)


def test_skew_matches_geometry():
    w = np.random.default_rng(2).normal(size=3)
    S = np.empty((3, 3))
    kern.skew(w, S)
    np.testing.assert_array_equal(S, geo.skew(w))


def test_left_jacobian_inverse_is_the_first_order_log_correction():
    rng = np.random.default_rng(3)
    for phi in [rng.normal(size=3) * 0.7, np.array([1e-6, 0, 0]), np.zeros(3)]:
        eta = rng.normal(size=3) * 1e-7
        Jl = np.empty((3, 3))
        kern.left_jacobian_inverse(phi, Jl)
        lhs = geo.so3_log((geo.so3_exp(eta[None]) @ geo.so3_exp(phi[None])))[0]
        np.testing.assert_allclose(lhs, phi + Jl @ eta, atol=1e-12)
