import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

import umiable_bench  # noqa: F401  (registers the ids)


def hold_action(width: float = 0.08) -> np.ndarray:
    """Sixteen identity waypoints: stay where you are."""
    a = np.zeros((16, 10))
    a[:, 3] = 1.0
    a[:, 7] = 1.0
    a[:, 9] = width
    return a
