import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

import umiable_bench  # noqa: F401  (registers the ids)


def hold_action(width: float = 0.08) -> np.ndarray:
    """Sixteen identity waypoints: stay where you are."""
    a = np.zeros((16, 10))
    a[:, 3] = 1.0
    a[:, 7] = 1.0
    a[:, 9] = width
    return a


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
        pytest.skip("no read-only folder available")
    finally:
        d.chmod(0o755)
