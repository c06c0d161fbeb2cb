"""Per-task demonstration strategies (registered with :func:`umiable_bench.tasks.plan.planner`).

Each planner reads the privileged initial state (object poses) and chooses a strategy at
random; the strategies differ in approach side, grasp height and pauses so that the
demonstration distribution is multimodal.
"""
from __future__ import annotations

import numpy as np

from umiable_bench.tasks import pick_and_place as pnp
from umiable_bench.tasks.common import R_DOWN, R_FORWARD, rot_z
from umiable_bench.tasks.plan import Plan, planner

OPEN = 0.08
CLOSED = 0.0


@planner("PickAndPlace")
def plan_pick_and_place(task, model, data, T_start, width, rng) -> Plan:
    can = task.can_pose(data)[:3, 3]
    bowl = task.bowl_center(data)
    strategy = rng.choice(["top_grasp", "side_grasp"])
    plan = Plan(T_start, width, rng, strategy=str(strategy))
    if strategy == "top_grasp":
        R = rot_z(rng.uniform(-0.6, 0.6)) @ R_DOWN
        depth = rng.uniform(0.02, 0.035)  # tcp below the can top
        grasp = can + np.array([0, 0, pnp.CAN_HALF_HEIGHT - depth])
        plan.move(grasp + [0, 0, rng.uniform(0.08, 0.14)], R, width=OPEN)
        plan.pause()
        plan.move(grasp, contact=True, speed=rng.uniform(0.15, 0.3))
        can_below_tcp = pnp.CAN_HALF_HEIGHT - depth
    else:
        yaw = rng.uniform(-0.6, 0.6)
        R = rot_z(yaw) @ R_FORWARD
        approach = R[:, 2]
        grasp = can + np.array([0, 0, rng.uniform(-0.015, 0.02)])
        pre = grasp - approach * rng.uniform(0.1, 0.14)
        plan.move(pre + [0, 0, 0.06], R, width=OPEN)
        plan.move(pre)
        plan.pause()
        plan.move(grasp, contact=True, speed=rng.uniform(0.15, 0.3))
        can_below_tcp = grasp[2] - can[2]
    plan.grip(CLOSED)
    plan.pause((0.2, 0.4))
    lift = plan.end_pose[:3, 3] + [0, 0, rng.uniform(0.12, 0.18)]
    plan.move(lift, contact=True, speed=rng.uniform(0.2, 0.35))
    # over the bowl: the can's bottom ~2 cm above the bowl floor, then let go
    release_z = bowl[2] + pnp.CAN_HALF_HEIGHT + can_below_tcp + rng.uniform(0.01, 0.025)
    target_xy = bowl[:2] + rng.uniform(-0.015, 0.015, 2)
    carry_z = max(lift[2], release_z + 0.06)
    plan.move(np.r_[target_xy, carry_z], speed=rng.uniform(0.3, 0.5))
    plan.move(np.r_[target_xy, release_z], contact=True, speed=rng.uniform(0.15, 0.25))
    plan.pause()
    plan.grip(OPEN)
    plan.pause((0.2, 0.4))
    back = -plan.end_pose[:3, 2] * 0.1 if strategy == "side_grasp" else np.zeros(3)
    plan.move(plan.end_pose[:3, 3] + back + [0, 0, 0.1])
    return plan


@planner("PegInHole")
def plan_peg_in_hole(task, model, data, T_start, width, rng) -> Plan:
    from umiable_bench.tasks import peg_in_hole as pih

    top = task.hole_top(data)
    # where the tip is relative to the tcp, as held after the settle
    tip_below_tcp = pih.PEG_HALF_LENGTH - pih.PEG_GRIP_OFFSET
    strategy = rng.choice(["hover_pause", "side_slide"])
    plan = Plan(T_start, width, rng, strategy=str(strategy))
    R_goal = rot_z(rng.uniform(-0.2, 0.2)) @ R_DOWN
    above = top + np.array([0, 0, tip_below_tcp])  # tcp when the tip touches the hole's mouth
    if strategy == "hover_pause":
        plan.move(above + [0, 0, rng.uniform(0.08, 0.15)], R_goal, width=CLOSED)
        plan.move(above + [0, 0, rng.uniform(0.01, 0.02)], contact=True, speed=rng.uniform(0.15, 0.3))
        plan.pause((0.5, 1.2))
    else:
        side = rng.choice([-1.0, 1.0])
        off = np.array([0.0, side * rng.uniform(0.08, 0.14), rng.uniform(0.02, 0.04)])
        plan.move(above + off + [0, 0, 0.06], R_goal, width=CLOSED)
        plan.move(above + off, contact=True, speed=rng.uniform(0.15, 0.3))
        plan.move(above + [0, 0, rng.uniform(0.008, 0.015)], speed=rng.uniform(0.1, 0.2))
        plan.pause((0.1, 0.3))
    plan.move(above - [0, 0, pih.INSERT_DEPTH + 0.012], contact=True, speed=rng.uniform(0.04, 0.08))
    plan.pause((0.3, 0.6))
    return plan


@planner("RotateValve")
def plan_rotate_valve(task, model, data, T_start, width, rng) -> Plan:
    from umiable_bench.tasks import rotate_valve as rv

    hub = task.hub(data)
    theta0 = task.angle(data)
    end = float(rng.choice([0.0, np.pi]))  # which end of the bar the hand goes for
    phi = theta0 + end
    strategy = str(rng.choice(["push", "cage"]))
    plan = Plan(T_start, width, rng, strategy=f"{strategy}_{'a' if end == 0 else 'b'}")
    r = rng.uniform(0.065, 0.085)
    z = hub[2] + rng.uniform(-0.004, 0.004)

    def at(angle: float, radius: float = r, dz: float = 0.0) -> np.ndarray:
        return np.array([hub[0] + radius * np.cos(angle), hub[1] + radius * np.sin(angle), z + dz])

    if strategy == "push":
        # closed fingers land just clockwise of the bar and sweep counter-clockwise
        R = rot_z(rng.uniform(-0.4, 0.4)) @ R_DOWN
        a0 = phi - rng.uniform(0.5, 0.6)
        a1 = phi + rv.TARGET_TURN + rng.uniform(0.35, 0.45)
        plan.move(at(a0, dz=rng.uniform(0.06, 0.1)), R, width=CLOSED)
        plan.move(at(a0), contact=True, speed=rng.uniform(0.15, 0.25))
        plan.pause()
        plan.follow(lambda s: _pose(at(a0 + s * (a1 - a0)), R), (a1 - a0) * r)
        plan.move(plan.end_pose[:3, 3] + [0, 0, 0.08])
    else:
        # open fingers straddle the bar, the hand yaws with it: the bar is caged
        def R_at(angle: float) -> np.ndarray:
            return rot_z(angle) @ R_DOWN  # finger axis (tcp y) tangent to the circle

        a1 = phi + rv.TARGET_TURN + rng.uniform(0.3, 0.4)  # a person turns on until it is done
        plan.move(at(phi, dz=rng.uniform(0.06, 0.1)), R_at(phi), width=0.04)
        plan.move(at(phi), contact=True, speed=rng.uniform(0.15, 0.25))
        plan.pause()
        plan.follow(lambda s: _pose(at(phi + s * (a1 - phi)), R_at(phi + s * (a1 - phi))), (a1 - phi) * r)
        plan.move(plan.end_pose[:3, 3] + [0, 0, 0.08])
    return plan


def _pose(p: np.ndarray, R: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    return T


@planner("OpenAndRetrieve")
def plan_open_and_retrieve(task, model, data, T_start, width, rng) -> Plan:
    from umiable_bench.tasks import open_and_retrieve as oar

    handle = task.handle_pos(data)
    can = task.can_pos(data)
    top = task.cabinet_top(data)
    front = task.front_x
    door_strategy = str(rng.choice(["push_forward", "push_down"]))
    grasp_strategy = str(rng.choice(["low", "high"]))
    plan = Plan(T_start, width, rng, strategy=f"{door_strategy}+{grasp_strategy}")
    hh = oar.HANDLE_HALF
    push = rng.uniform(0.29, 0.32)  # how far the door slides
    finger = 0.01  # half thickness of the closed finger pair across y
    y_contact = handle[1] - hh[1] - finger  # tcp y when the fingers touch the handle
    z = handle[2] + rng.uniform(-0.02, 0.02)
    if door_strategy == "push_forward":
        R = R_FORWARD
        x = handle[0] - 0.008  # fingertips (1 cm past the tcp) reach into the handle's depth
    else:
        R = rot_z(rng.uniform(-0.3, 0.3)) @ R_DOWN
        x = handle[0]
    start = np.array([x, y_contact - rng.uniform(0.03, 0.05), z])
    plan.move(start + [-0.1, 0, 0.05], R, width=CLOSED)
    plan.move(start, contact=True, speed=rng.uniform(0.15, 0.25))
    plan.pause()
    plan.move(np.array([x, y_contact + push, z]), contact=True)
    plan.move(plan.end_pose[:3, 3] + [-0.08, 0, 0.02])
    # reach in, horizontally, to grasp the can from the front
    R = R_FORWARD
    gz = can[2] + (rng.uniform(-0.025, -0.005) if grasp_strategy == "low" else rng.uniform(0.01, 0.03))
    grasp = np.array([can[0], can[1], gz])
    pre = np.array([front - rng.uniform(0.1, 0.13), can[1], gz])
    plan.move(pre, R, width=OPEN)
    plan.pause()
    plan.move(grasp, contact=True, speed=rng.uniform(0.15, 0.25))
    plan.grip(CLOSED)
    plan.pause((0.2, 0.4))
    plan.move(grasp + [0, 0, 0.025], contact=True, speed=rng.uniform(0.1, 0.2))
    out = np.array([front - 0.07, can[1], gz + 0.025])
    plan.move(out, contact=True, speed=rng.uniform(0.15, 0.25))
    # up over the cabinet top and onto it
    can_below_tcp = gz - can[2]
    place_z = top[2] + oar.CAN_HALF_HEIGHT + can_below_tcp + rng.uniform(0.008, 0.018)
    plan.move(np.array([out[0], out[1], place_z + 0.05]), speed=rng.uniform(0.3, 0.5))
    place = np.array([top[0] + rng.uniform(-0.05, 0.02), top[1] + rng.uniform(-0.12, 0.12), place_z])
    plan.move(place + [0, 0, 0.05])
    plan.move(place, contact=True, speed=rng.uniform(0.1, 0.2))
    plan.pause()
    plan.grip(OPEN)
    plan.pause((0.2, 0.4))
    plan.move(place + [-0.12, 0, 0.03])
    return plan
