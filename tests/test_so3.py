"""umiable_bench.so3: its compiled one-rotation helpers agree with its batched numpy functions,
including wide angles and the series near zero, and rot6d's compiled Gram-Schmidt and its
pull-back are the numpy decoding and torch's autograd through it."""
import numpy as np
import pytest

import torch

from umiable_bench import so3 as geo
from umiable_bench import so3 as kern
from oracles import geometry_t as gt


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
        kern.log_into(R[b], out)
        np.testing.assert_allclose(out, geo.so3_log(R[b][None])[0], atol=1e-9)


@pytest.mark.parametrize("max_angle", [0.3, np.pi * 0.999])
def test_exp_matches_geometry_and_inverts_the_log(max_angle):
    w = _rotation_vectors(np.random.default_rng(1), 64, max_angle)
    E, back = np.empty((3, 3)), np.empty(3)
    for b in range(64):
        kern.exp_into(w[b, 0], w[b, 1], w[b, 2], E)
        np.testing.assert_allclose(E, geo.so3_exp(w[b]), atol=1e-14)
        kern.log_into(E, back)
        np.testing.assert_allclose(back, w[b], atol=1e-7 if np.linalg.norm(w[b]) > 3.1 else 1e-12)


def test_skew_matches_geometry():
    w = np.random.default_rng(2).normal(size=3)
    S = np.empty((3, 3))
    kern.skew_into(w, S)
    np.testing.assert_array_equal(S, geo.skew(w))


def test_left_jacobian_inverse_is_the_first_order_log_correction():
    rng = np.random.default_rng(3)
    for phi in [rng.normal(size=3) * 0.7, np.array([1e-6, 0, 0]), np.zeros(3)]:
        eta = rng.normal(size=3) * 1e-7
        Jl = np.empty((3, 3))
        kern.left_jacobian_inverse(phi, Jl)
        lhs = geo.so3_log((geo.so3_exp(eta[None]) @ geo.so3_exp(phi[None])))[0]
        np.testing.assert_allclose(lhs, phi + Jl @ eta, atol=1e-12)


@pytest.mark.parametrize("floor", [kern.NORM_FLOOR, 1e-6])
def test_rot6d_columns_are_the_numpy_decoding_and_pull_back_as_autograd(floor):
    rng = np.random.default_rng(4)
    c0, c1, c2, d, ns = np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.empty(2)
    scratch = [np.empty(3) for _ in range(5)]
    for _ in range(20):
        r = rng.normal(size=6)
        kern.rot6d_columns(r, floor, c0, c1, c2, d, ns)
        np.testing.assert_allclose(np.stack([c0, c1, c2], axis=1), geo.rot6d_to_mat(r), rtol=0, atol=1e-15)
        np.testing.assert_allclose(ns, [np.linalg.norm(r[:3]), np.linalg.norm(d)], rtol=1e-15)
        Rb = rng.normal(size=(3, 3))
        r_bar = np.zeros(6)
        kern.rot6d_columns_vjp(r, floor, c0, c1, c2, d, ns, Rb, r_bar, *scratch)
        rt = torch.tensor(r, requires_grad=True)
        (gt.rot6d_to_mat_t(rt) * torch.tensor(Rb)).sum().backward()
        np.testing.assert_allclose(r_bar, rt.grad.numpy(), rtol=1e-12, atol=1e-14)
