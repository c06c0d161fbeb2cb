"""The EE reference a controller tracks during a step (umiable_bench/reference.py): waypoint
timing, interpolation (linear, slerp the short way), holding, the cached 50 Hz grid, and the
torch twin the tracking costs roll on."""
import numpy as np
import pytest
import torch

from umiable_bench import geometry as geo
from umiable_bench.reference import CONTROL_DT, POLICY_DT, Reference
from oracles.ur10e_cost import interpolate_waypoints_t
from oracles import geometry_t as gt


def _angle(R0, R1):
    return np.linalg.norm(geo.so3_log(np.swapaxes(R0, -1, -2) @ R1), axis=-1)


def _action(rng, H=16, turn=0.6):
    """Relative waypoints: a wandering path, turning up to ``turn`` rad per waypoint."""
    a = np.zeros((H, 10))
    p, R = np.zeros(3), np.eye(3)
    for k in range(H):
        p = p + rng.normal(0, 0.03, 3)
        R = R @ geo.so3_exp(rng.normal(size=3) / np.sqrt(3) * turn)
        a[k, :9] = geo.pose_to_vec9(geo.make_pose(p, R))
        a[k, 9] = rng.uniform(0, 0.08)
    return a


@pytest.fixture
def case():
    rng = np.random.default_rng(0)
    T_now = geo.make_pose(rng.normal(size=3), geo.random_rotation(rng))
    a = _action(rng)
    return T_now, a, Reference.from_action(T_now, a, 0.05)


def test_waypoints_are_reached_at_their_times(case):
    T_now, a, ref = case
    assert ref.horizon == 16 and ref.duration == pytest.approx(16 * POLICY_DT)
    T_way = T_now @ geo.vec9_to_pose(a[:, :9])  # the actions are relative to the pose now
    p, R, w = ref.sample(POLICY_DT * np.arange(17))
    np.testing.assert_allclose(p, np.concatenate([T_now[None, :3, 3], T_way[:, :3, 3]]), atol=1e-12)
    np.testing.assert_allclose(R, np.concatenate([T_now[None, :3, :3], T_way[:, :3, :3]]), atol=1e-12)
    np.testing.assert_allclose(w, np.r_[0.05, a[:, 9]], atol=1e-15)


def test_linear_in_position_and_width_slerp_in_rotation_between(case):
    T_now, a, ref = case
    for k, s in [(0, 0.3), (4, 0.5), (15, 0.8)]:
        t = (k + s) * POLICY_DT
        (p,), (R,), (w,) = ref.sample(t)
        np.testing.assert_allclose(p, (1 - s) * ref.positions[k] + s * ref.positions[k + 1], atol=1e-12)
        assert w == pytest.approx((1 - s) * ref.widths[k] + s * ref.widths[k + 1], abs=1e-15)
        R0, R1 = ref.rotations[k], ref.rotations[k + 1]
        np.testing.assert_allclose(R, geo.slerp(R0, R1, s), atol=1e-12)  # on the geodesic
        np.testing.assert_allclose(_angle(R0, R), s * _angle(R0, R1), atol=1e-12)


def test_rotation_takes_the_short_way():
    """Turns of 2.5 rad per waypoint about one axis: each segment goes the 2.5 rad way, not
    the 3.78 rad one, whatever sign the waypoints' quaternions come with."""
    a = np.zeros((16, 10))
    for k in range(16):
        a[k, :9] = geo.pose_to_vec9(geo.make_pose(np.zeros(3), geo.so3_exp(np.array([0, 0, 2.5 * (k + 1)]))))
    ref = Reference.from_action(np.eye(4), a, 0.0)
    for k in range(16):
        R0 = ref.rotations[k]
        _, (R,), _ = ref.sample((k + 0.5) * POLICY_DT)
        np.testing.assert_allclose(_angle(R0, R), 1.25, atol=1e-9)
        np.testing.assert_allclose(geo.so3_log(R0.T @ R), [0, 0, 1.25], atol=1e-9)


def test_held_past_the_last_waypoint_and_clamped_before_the_anchor(case):
    _, _, ref = case
    p, R, w = ref.sample([-0.5, 0.0, ref.duration, ref.duration + 0.37, 10.0])
    for i in (0, 1):
        np.testing.assert_array_equal(p[i], ref.positions[0])
    for i in (2, 3, 4):
        np.testing.assert_allclose(p[i], ref.positions[-1], atol=1e-15)
        np.testing.assert_allclose(R[i], ref.rotations[-1], atol=1e-12)
        assert w[i] == pytest.approx(ref.widths[-1])


def test_the_cached_grid_and_the_point_queries_agree(case):
    _, _, ref = case
    assert len(ref.grid_times) == int(round(ref.duration / CONTROL_DT)) + 1
    p, q, w = ref._interpolate(ref.grid_times)
    np.testing.assert_array_equal(p, ref.grid_positions)
    np.testing.assert_array_equal(q, ref.grid_quats)
    np.testing.assert_array_equal(w, ref.grid_widths)
    np.testing.assert_allclose(ref.grid_rotations, geo.quat_to_mat(ref.grid_quats), atol=1e-15)
    for t in (0.02, 0.46, 1.6):  # on the grid: read from the cache
        k = ref.grid_index(t)
        assert k is not None and ref.grid_times[k] == pytest.approx(t)
        np.testing.assert_array_equal(ref.pose_at(t)[1], ref.grid_rotations[k])
        np.testing.assert_array_equal(ref.quat_at(t), ref.grid_quats[k])
        assert ref.width_at(t) == ref.grid_widths[k]
    for t in (0.013, 0.777):  # off it: interpolated
        assert ref.grid_index(t) is None
        p, R, w = ref.sample(t)
        np.testing.assert_array_equal(ref.pose_at(t)[0], p[0])
        np.testing.assert_allclose(geo.quat_to_mat(ref.quat_at(t)), R[0], atol=1e-12)
        assert ref.width_at(t) == pytest.approx(w[0], abs=1e-15)


def test_the_knots_are_the_samples_at_those_times(case):
    """``knots(t, spacing, n)`` (an MPC's knots, read from the grid) is ``sample`` at
    ``t + spacing * (1..n)``, bit for bit: on the grid, past the end of it (held), off it
    (interpolated) and with a spacing off the grid."""
    _, _, ref = case
    for t in [i * CONTROL_DT for i in range(80)] + [-0.04, 0.013, 1.7]:
        for spacing in (0.04, 0.1, 0.02, 0.03):
            p, R = ref.knots(t, spacing, 16)
            p_s, R_s, _ = ref.sample(t + spacing * np.arange(1, 17))
            np.testing.assert_array_equal(p, p_s)
            np.testing.assert_array_equal(R, R_s)


@pytest.mark.parametrize("substeps", [5, 1])
def test_torch_twin_is_the_reference_on_the_control_grid(substeps):
    """``interpolate_waypoints_t`` (what the UR10e's tracking cost rolls its controller on)
    gives the knots the env's Reference gives its controller."""
    rng = np.random.default_rng(1)
    T_now = geo.make_pose(rng.normal(size=3), geo.random_rotation(rng))
    A = np.stack([_action(rng, turn=1.2) for _ in range(3)])
    T_way = T_now @ geo.vec9_to_pose(A[..., :9])
    p_t, R_t = interpolate_waypoints_t(torch.as_tensor(T_now), torch.as_tensor(T_way), substeps)
    assert p_t.shape == (3, 16 * substeps, 3) and R_t.shape == (3, 16 * substeps, 3, 3)
    t = POLICY_DT / substeps * np.arange(1, 16 * substeps + 1)
    for b in range(3):
        p, R, _ = Reference.from_action(T_now, A[b], 0.0).sample(t)
        np.testing.assert_allclose(p_t[b].numpy(), p, atol=1e-12)
        np.testing.assert_allclose(R_t[b].numpy(), R, atol=1e-12)
    # the knots on the waypoints are the waypoints themselves, exactly
    np.testing.assert_array_equal(R_t[:, substeps - 1::substeps].numpy(), T_way[..., :3, :3])


def test_torch_twin_is_differentiable():
    rng = np.random.default_rng(2)
    T_now = torch.as_tensor(geo.make_pose(rng.normal(size=3), geo.random_rotation(rng)))
    v = torch.as_tensor(_action(rng, H=3)[None, :, :9], dtype=torch.float64).requires_grad_(True)

    def knots(x):
        p, R = interpolate_waypoints_t(T_now, T_now @ gt.vec9_to_pose_t(x), 4)
        return p, R

    assert torch.autograd.gradcheck(knots, (v,))


_ARRAYS = ("times", "positions", "rotations", "quats", "widths", "grid_times", "grid_positions", "grid_quats",
           "grid_widths", "grid_rotations")


def _raw_action(rng, H=16):
    """Rot6d columns as a policy gives them (not orthonormal, of any length), positions
    and widths anywhere in range."""
    a = np.empty((H, 10))
    a[:, :3] = rng.normal(0, 0.1, (H, 3))
    a[:, 3:9] = rng.normal(size=(H, 6)) * np.exp(rng.uniform(-3, 3, (H, 1)))
    a[:, 9] = rng.uniform(0, 0.08, H)
    return a
