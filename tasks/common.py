"""Shared pieces of the task definitions: canonical gripper orientations, prop builders."""
from __future__ import annotations

import numpy as np
from dm_control import mjcf

from umiable_bench.geometry import rot_z  # noqa: F401  (the tasks' import of it)

# tcp pointing down, fingers opening along world y, camera on the far side (+x), as a hand
# holding the UMI gripper points it down; pitching it up by 90 degrees gives R_FORWARD.
R_DOWN = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])
# tcp pointing along +x (horizontal), fingers opening along world y, camera on top.
R_FORWARD = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])


def can_model(name: str = "can", radius: float = 0.03, half_height: float = 0.06,
              mass: float = 0.25) -> mjcf.RootElement:
    """A soda-can-like cylinder, its frame at the centre."""
    root = mjcf.RootElement(model=name)
    body = root.worldbody.add("body", name="body")
    body.add("geom", name="geom", type="cylinder", size=[radius, half_height], mass=mass,
             rgba=[0.8, 0.1, 0.1, 1], friction=[1.0, 0.02, 0.0001], condim=4)
    body.add("site", name="center", size=[0.004], rgba=[0, 1, 0, 0.5], group=3)
    return root
