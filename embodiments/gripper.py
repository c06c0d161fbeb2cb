"""The UMI-like parallel gripper every embodiment carries (``assets/umi_gripper.xml``)."""
from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
from dm_control import mjcf

from umiable_bench import scene

ASSET = Path(__file__).parent / "assets" / "umi_gripper.xml"
MAX_WIDTH = 0.08
# T_mount_tcp: the tcp site in the mount frame (kept in sync with the asset by a test).
TCP_OFFSET = np.array([0.0, 0.0, 0.09])


class Gripper:
    """Loads the gripper MJCF and, once the scene is compiled, reads and commands it."""

    max_width = MAX_WIDTH

    def __init__(self) -> None:
        self.mjcf_model = mjcf.from_path(str(ASSET))
        self.mount = self.mjcf_model.find("body", "mount")

    # -- after compile -------------------------------------------------------------------
    def bind(self, model: mujoco.MjModel) -> None:
        m = self.mjcf_model
        self.tcp_site = scene.site_id(model, m.find("site", "tcp").full_identifier)
        self.mount_body = scene.body_id(model, self.mount)
        self.camera = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, m.find("camera", "wrist").full_identifier)
        self.finger_qadr = np.array([model.jnt_qposadr[scene.joint_id(model, m.find("joint", n).full_identifier)]
                                     for n in ("finger_left", "finger_right")])
        self.finger_dadr = np.array([model.jnt_dofadr[scene.joint_id(model, m.find("joint", n).full_identifier)]
                                     for n in ("finger_left", "finger_right")])
        self.actuators = np.array([scene.actuator_id(model, m.find("actuator", n).full_identifier)
                                   for n in ("finger_left", "finger_right")])
        self.finger_geoms = np.array([scene.geom_id(model, m.find("geom", n).full_identifier)
                                      for n in ("finger_left", "finger_right")])
        self.geoms = scene.geoms_of_body_tree(model, self.mount_body)

    def provenance_config(self) -> dict:
        """The gripper's configuration for the records' hash: its MJCF, the tcp offset, the
        widest opening."""
        return {"asset": ASSET, "tcp_offset": TCP_OFFSET, "max_width": MAX_WIDTH}

    def width(self, data: mujoco.MjData) -> float:
        return float(data.qpos[self.finger_qadr].sum())

    @staticmethod
    def finger_commands(widths):
        """Each finger's position command for gripper width commands (clipped to the range):
        a scalar or an array (the env takes a whole step's 50 Hz widths at once)."""
        return 0.5 * np.clip(widths, 0.0, MAX_WIDTH)

    def command(self, data: mujoco.MjData, width: float) -> None:
        data.ctrl[self.actuators] = float(self.finger_commands(width))

    def set_width(self, data: mujoco.MjData, width: float) -> None:
        """Teleport the fingers (reset only) and command the same width."""
        data.qpos[self.finger_qadr] = float(self.finger_commands(width))
        data.qvel[self.finger_dadr] = 0.0
        self.command(data, width)

    def tcp_pose(self, data: mujoco.MjData) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = data.site_xmat[self.tcp_site].reshape(3, 3)
        T[:3, 3] = data.site_xpos[self.tcp_site]
        return T
