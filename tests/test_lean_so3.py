"""The lean SO(3) helpers on the IK and MPC hot paths agree with umiable_bench.geometry."""
import numpy as np

from umiable_bench import geometry as geo
from umiable_bench.embodiments.ik import rotation_log, skew_pairing
from umiable_bench.embodiments.uam_model import cross, exp_so3


def test_rotation_log_matches_geometry_including_wide_angles():
    rng = np.random.default_rng(0)
    w = rng.normal(size=(64, 3))
    w *= rng.uniform(0, np.pi * 0.999, (64, 1)) / np.linalg.norm(w, axis=1, keepdims=True)
    w[0] = 0.0
    w[1] = [1e-9, 0, 0]
    R = geo.so3_exp(w)
    np.testing.assert_allclose(rotation_log(R), geo.so3_log(R), atol=1e-10)


def test_exp_and_cross_match():
    rng = np.random.default_rng(1)
    w = rng.normal(size=(32, 3))
    w[0] = 0.0
    np.testing.assert_allclose(exp_so3(w), geo.so3_exp(w), atol=1e-12)
    a, b = rng.normal(size=(2, 32, 3))
    np.testing.assert_allclose(cross(a, b), np.cross(a, b), atol=1e-12)


def test_skew_pairing_is_the_frobenius_pairing():
    rng = np.random.default_rng(2)
    M, w = rng.normal(size=(5, 3, 3)), rng.normal(size=(5, 3))
    lhs = np.einsum("bij,bij->b", M, geo.skew(w))
    np.testing.assert_allclose(lhs, np.einsum("bi,bi->b", w, skew_pairing(M)), atol=1e-12)
