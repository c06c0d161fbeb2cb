"""Scene composition with ``dm_control.mjcf``.

An :class:`Arena` owns the world: floor, lights, an optional table, physics options.
A task attaches its props (``arena.add_prop``), an embodiment attaches its robot
(``arena.attach_robot``). :meth:`Arena.compile` returns a raw ``mujoco.MjModel`` so the hot
loop runs on MuJoCo directly, without the dm_control Physics wrapper.

World frame: z up, the table centred at the origin with its top at ``TABLE_TOP_Z``; robots
stand (or fly) on the -x side and face +x.
"""
from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from dm_control import mjcf

PHYSICS_TIMESTEP = 0.002
TABLE_TOP_Z = 0.75
TABLE_HALF_SIZE = (0.45, 0.6)


@dataclass(frozen=True)
class ArenaConfig:
    """What the world holds besides props and robots."""

    table: bool = True
    table_half_size: tuple[float, float] = TABLE_HALF_SIZE
    table_top_z: float = TABLE_TOP_Z
    offscreen_size: tuple[int, int] = (640, 480)


class Arena:
    """The MJCF root every task and embodiment attaches into."""

    def __init__(self, config: ArenaConfig | None = None) -> None:
        self.config = config or ArenaConfig()
        root = mjcf.RootElement(model="umiable_arena")
        root.compiler.angle = "radian"
        root.compiler.autolimits = True
        root.option.timestep = PHYSICS_TIMESTEP
        root.option.gravity = [0.0, 0.0, -9.81]
        # implicitfast integrates the servos' velocity terms implicitly: stiff finger and
        # joint servos stay stable at 2 ms.
        root.option.integrator = "implicitfast"
        root.option.cone = "elliptic"
        root.option.noslip_iterations = 0
        root.size.memory = "8M"
        vis = root.visual
        vis.__getattr__("global").offwidth = self.config.offscreen_size[0]
        vis.__getattr__("global").offheight = self.config.offscreen_size[1]
        vis.headlight.ambient = [0.35, 0.35, 0.35]
        vis.headlight.diffuse = [0.5, 0.5, 0.5]
        root.asset.add("texture", name="grid", type="2d", builtin="checker", width=256,
                       height=256, rgb1=[0.32, 0.34, 0.38], rgb2=[0.26, 0.28, 0.31])
        root.asset.add("material", name="grid", texture="grid", texrepeat=[8, 8], reflectance=0.05)
        root.asset.add("material", name="table", rgba=[0.55, 0.42, 0.30, 1.0])
        wb = root.worldbody
        wb.add("light", name="top", pos=[0, 0, 3.0], dir=[0, 0, -1], directional=True,
               diffuse=[0.7, 0.7, 0.7], castshadow=False)
        wb.add("light", name="key", pos=[-1.5, -1.0, 2.5], dir=[1.5, 1.0, -1.5],
               diffuse=[0.3, 0.3, 0.3], castshadow=False)
        wb.add("geom", name="floor", type="plane", size=[4, 4, 0.05], material="grid")
        wb.add("camera", name="overview", pos=[-1.6, -1.1, 1.9], xyaxes=[0.57, -0.82, 0, 0.42, 0.29, 0.86])
        if self.config.table:
            hx, hy = self.config.table_half_size
            h = self.config.table_top_z
            wb.add("geom", name="table", type="box", pos=[0, 0, h / 2], size=[hx, hy, h / 2],
                   material="table", friction=[0.8, 0.01, 0.0001])
        self.root = root

    @property
    def table_top_z(self) -> float:
        return self.config.table_top_z if self.config.table else 0.0

    def add_prop(self, prop: mjcf.RootElement, pos=(0.0, 0.0, 0.0), quat=(1.0, 0.0, 0.0, 0.0),
                 free: bool = False) -> mjcf.Element:
        """Attach a prop model; ``free`` adds a free joint on the attachment frame."""
        frame = self.root.attach(prop)
        frame.pos = list(pos)
        frame.quat = list(quat)
        if free:
            frame.add("freejoint")
        return frame

    def attach_robot(self, robot: mjcf.RootElement, pos=(0.0, 0.0, 0.0), quat=(1.0, 0.0, 0.0, 0.0),
                     free: bool = False) -> mjcf.Element:
        """Attach an embodiment's model (same mechanism as props; kept apart for clarity)."""
        return self.add_prop(robot, pos=pos, quat=quat, free=free)

    def compile(self) -> mujoco.MjModel:
        xml = self.root.to_xml_string()
        return mujoco.MjModel.from_xml_string(xml, self.root.get_assets())


def name_of(element: mjcf.Element) -> str:
    """The compiled-model name of an MJCF element (with its attachment prefixes)."""
    return element.full_identifier


def body_id(model: mujoco.MjModel, element_or_name) -> int:
    name = element_or_name if isinstance(element_or_name, str) else name_of(element_or_name)
    i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
    if i < 0:
        raise KeyError(f"no body named {name!r} in the compiled scene")
    return i


def _obj_id(model, kind, name: str) -> int:
    i = mujoco.mj_name2id(model, kind, name)
    if i < 0:
        raise KeyError(f"no {kind.name[6:].lower()} named {name!r} in the compiled scene")
    return i


def geom_id(model, name: str) -> int:
    return _obj_id(model, mujoco.mjtObj.mjOBJ_GEOM, name)


def site_id(model, name: str) -> int:
    return _obj_id(model, mujoco.mjtObj.mjOBJ_SITE, name)


def joint_id(model, name: str) -> int:
    return _obj_id(model, mujoco.mjtObj.mjOBJ_JOINT, name)


def actuator_id(model, name: str) -> int:
    return _obj_id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, name)


def free_joint_addr(model: mujoco.MjModel, body: int) -> tuple[int, int]:
    """(qpos address, qvel address) of the free joint that carries ``body``.

    dm_control puts an attached model's free joint on the attachment frame, so this walks up
    from ``body`` to the first ancestor with a free joint.
    """
    b = body
    while b > 0:
        for j in range(model.body_jntadr[b], model.body_jntadr[b] + model.body_jntnum[b]):
            if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
                return int(model.jnt_qposadr[j]), int(model.jnt_dofadr[j])
        b = model.body_parentid[b]
    raise KeyError(f"body {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, body)!r} has no free joint")


def geoms_of_body_tree(model: mujoco.MjModel, root_body: int) -> np.ndarray:
    """Ids of every geom on ``root_body`` and its descendants."""
    bodies = {root_body}
    for b in range(model.nbody):
        p = b
        while p > 0:
            if p in bodies:
                bodies.add(b)
                break
            p = model.body_parentid[p]
    return np.array([g for g in range(model.ngeom) if model.geom_bodyid[g] in bodies], dtype=int)


def in_contact(model: mujoco.MjModel, data: mujoco.MjData, geoms_a, geoms_b) -> bool:
    """Whether any active contact pairs a geom of ``geoms_a`` with one of ``geoms_b``."""
    n = data.ncon
    if n == 0:
        return False
    # sets, not np.isin: a handful of contacts, checked at every waypoint (np.isin's set-up
    # costs fifty times the lookups)
    a, b = {int(g) for g in np.ravel(geoms_a)}, {int(g) for g in np.ravel(geoms_b)}
    contact = data.contact
    return any((g1 in a and g2 in b) or (g2 in a and g1 in b)
               for g1, g2 in zip(contact.geom1[:n].tolist(), contact.geom2[:n].tolist()))
