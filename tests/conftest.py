import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

import umiable_bench  # noqa: F401  (registers the ids)
from umiable_bench import geometry as geo


def hold_action(width: float = 0.08) -> np.ndarray:
    """Sixteen identity waypoints: stay where you are."""
    a = np.zeros((16, 10))
    a[:, 3] = 1.0
    a[:, 7] = 1.0
    a[:, 9] = width
    return a


def step_action(dx, yaw, axis, width):
    """Every waypoint at one far pose: the largest possible demand on the UR10e's speed limits."""
    a = hold_action(width)
    a[:, axis] = dx
    c, s = np.cos(yaw), np.sin(yaw)
    a[:, 3:9] = [c, s, 0.0, -s, c, 0.0]
    return a


# (dx, yaw, axis) of step_action: references that saturate the UR10e's speed and acceleration limits
SATURATING = [(0.2, 3.0, 0), (0.3, 0.0, 1), (0.2, 2.0, 2), (-0.3, -3.0, 0), (0.25, 1.0, 1)]


def line_actions(rng, B, speed, rot=0.3):
    """``B`` actions ``[B, 16, 10]`` (float64, requiring grad): straight lines at ``speed`` m/s
    (below 0.6 m/s: within 1 m over the 1.6 s), turning at up to ``rot`` rad/s; the UAMs'
    tracking-cost and tick tests."""
    import torch

    a = np.zeros((B, 16, 10))
    for b in range(B):
        v = rng.normal(size=3)
        v *= speed / np.linalg.norm(v)
        w = rng.normal(size=3) * rot
        for k in range(16):
            t = 0.1 * (k + 1)
            a[b, k, :9] = geo.pose_to_vec9(geo.make_pose(v * t + rng.normal(0, 0.003, 3), geo.so3_exp(w * t)))
    return torch.tensor(a, dtype=torch.float64, requires_grad=True)


def same_buffer(a, b) -> None:
    """Two replay buffers hold the same attrs, episodes, keys, dtypes and values."""
    assert a.attrs == b.attrs
    np.testing.assert_array_equal(a.episode_ends, b.episode_ends)
    assert set(a.data) == set(b.data) and set(a.meta) == set(b.meta)
    for k in a.data:
        assert a.data[k].dtype == b.data[k].dtype
        np.testing.assert_array_equal(a.data[k], b.data[k], err_msg=k)
    for k in a.meta:
        assert a.meta[k].dtype == b.meta[k].dtype
        np.testing.assert_array_equal(a.meta[k], b.meta[k], err_msg=k)


@pytest.fixture
def readonly_dir(tmp_path):
    """A folder nobody may write in: a 0o555 folder, or /sys where root ignores mode bits."""
    d = tmp_path / "ro"
    d.mkdir()
    d.chmod(0o555)
    try:
        try:
            (d / "probe").mkdir()
        except PermissionError:
            yield d
            return
        (d / "probe").rmdir()
        try:
            Path("/sys/umiable-probe").mkdir()
        except OSError:
            yield Path("/sys")
            return
        Path("/sys/umiable-probe").rmdir()
        pytest.fail("no read-only folder on this machine: the test needs a 0o555 folder it cannot "
                    "write in, or /sys when run as root")
    finally:
        d.chmod(0o755)
