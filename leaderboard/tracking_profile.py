"""How a robot tracks without a policy: the probes behind a UMI-ability card's tracking profile.

Each probe runs the robot in a task's scene from one seeded start, with the env's own step,
under the env's anchor (:mod:`umiable_bench.anchor`; each chunk is made relative to
``env.anchor_pose()``, as a policy's action is read):

- :func:`hold_still`: every action says "hold where you are" (sixteen identity waypoints)
  for :data:`HOLD_SECONDS`; the tcp's distance from its start pose is the drift the anchor
  turns the robot's lag into. Beside it the same time with each chunk re-expressed so that
  its target is the start pose fixed in the world: the robot's error to a still target.
- :func:`speed_sweep`: one step of a straight reference at each of :data:`SPEEDS` in each of
  :data:`DIRECTIONS` (world frame), from a copy of the same start: the step's mean tcp error
  to the reference against the reference's speed.
- :func:`cost_fidelity`: at a few states, :data:`CANDIDATES` line references of random speed,
  direction and turn; each one's predicted ``tracking_cost`` and its realized mean tcp error
  when executed for one step from a copy of the env. The within-state rank correlation
  (Spearman) says how well the cost orders what the robot then does, which is all that
  guidance by its gradient can use.
"""
from __future__ import annotations

import copy
import math
from typing import Any

import numpy as np
import torch

from umiable_bench import geometry as geo
from umiable_bench.reference import POLICY_DT

HOLD_SECONDS = 8.0
SPEEDS = (0.05, 0.1, 0.2, 0.3, 0.45, 0.6)  # m/s: the demonstrator's peaks are 0.3-0.8
DIRECTIONS = ((1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, 1.0), (-0.6, 0.6, 0.52))  # world, unit (last ~1)
FIDELITY_STATES = 4
CANDIDATES = 8
HORIZON = 16


def _chunk(T_now: np.ndarray, targets: np.ndarray, width: float) -> np.ndarray:
    """The action ``(16, 10)`` whose waypoints are the world poses ``targets (16, 4, 4)``,
    expressed relative to ``T_now`` as every action is."""
    rel = geo.pose_inv(T_now)[None] @ targets
    a = np.empty((HORIZON, 10))
    a[:, :9] = [geo.pose_to_vec9(T) for T in rel]
    a[:, 9] = width
    return a


def _identity(width: float) -> np.ndarray:
    a = np.zeros((HORIZON, 10))
    a[:, 3] = a[:, 7] = 1.0
    a[:, 9] = width
    return a


def line_action(T_now: np.ndarray, velocity: np.ndarray, omega: np.ndarray, width: float) -> np.ndarray:
    """A straight reference from the tcp at ``velocity`` (m/s, world frame), turning at
    ``omega`` (rad/s, tool frame), over the action's 16 waypoints."""
    t = POLICY_DT * np.arange(1, HORIZON + 1)
    targets = np.array([geo.make_pose(T_now[:3, 3] + velocity * tk, T_now[:3, :3] @ geo.so3_exp(omega * tk))
                        for tk in t])
    return _chunk(T_now, targets, width)


def _width(env) -> float:
    return float(env.gripper.width(env.data))


def _steps(seconds: float) -> int:
    return int(round(seconds / (POLICY_DT * 8)))


def hold_still(env, seed: int) -> dict[str, Any]:
    """Drift under "hold where you are" and the error to a world-fixed target, each over
    :data:`HOLD_SECONDS` from the seeded start: per step the tcp's distance from its start
    position (mm), the final and largest drift and the mean and largest error, and how each
    run ended (``None``: it ran the whole time)."""
    out: dict[str, Any] = {}
    for kind in ("hold", "fixed"):
        env.reset(seed=seed)
        T0 = env.embodiment.ee_pose(env.data).copy()
        width = _width(env)
        trace, ended = [], None
        for _ in range(_steps(HOLD_SECONDS)):
            T_now = env.anchor_pose()
            a = _identity(width) if kind == "hold" else _chunk(T_now, np.repeat(T0[None], HORIZON, 0), width)
            *_, terminated, truncated, info = env.step(a)
            trace.append(1000 * float(np.linalg.norm(env.embodiment.ee_pose(env.data)[:3, 3] - T0[:3, 3])))
            if terminated or truncated:
                ended = info.get("failure") or ("success" if info.get("success") else "time limit")
                break
        out[kind] = {"trace_mm": trace, "ended": ended}
    out["drift_mm"], out["drift_max_mm"] = out["hold"]["trace_mm"][-1], max(out["hold"]["trace_mm"])
    out["fixed_mean_mm"] = float(np.mean(out["fixed"]["trace_mm"]))
    out["fixed_max_mm"] = max(out["fixed"]["trace_mm"])
    return out


def speed_sweep(env, seed: int) -> dict[str, Any]:
    """Per speed of :data:`SPEEDS`, the step's mean tcp error to the reference (mm) in each
    direction of :data:`DIRECTIONS`, from copies of one seeded start (NaN where the step
    ended the episode before a tick ran)."""
    env.reset(seed=seed)
    start = copy.deepcopy(env)
    T0, width = env.anchor_pose().copy(), _width(env)
    errors = []
    for v in SPEEDS:
        row = []
        for d in DIRECTIONS:
            e = copy.deepcopy(start)
            info = e.step(line_action(T0, v * np.asarray(d) / np.linalg.norm(d), np.zeros(3), width))[-1]
            row.append(1000 * float(info["tracking_error"]))
        errors.append(row)
    return {"speeds": list(SPEEDS), "errors_mm": errors}


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """The rank correlation of ``x`` and ``y`` (ties share their mean rank); NaN where either
    is constant."""
    def ranks(v):
        order = np.argsort(v, kind="stable")
        r = np.empty(len(v))
        r[order] = np.arange(len(v), dtype=float)
        for u in np.unique(v):  # ties: their mean rank
            r[v == u] = r[v == u].mean()
        return r

    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if np.ptp(x) == 0 or np.ptp(y) == 0:
        return float("nan")
    return float(np.corrcoef(ranks(x), ranks(y))[0, 1])


def cost_fidelity(env, seed: int) -> dict[str, Any]:
    """At :data:`FIDELITY_STATES` states along a slow seeded motion from the start, the
    predicted ``tracking_cost`` of :data:`CANDIDATES` line references (speeds 0.05-0.6 m/s,
    turns up to 0.6 rad/s) and each one's realized mean tcp error (mm) over one executed step
    from a copy of the env; the per-state Spearman correlations and their median (NaN where
    the cost is constant: it orders nothing)."""
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    states = []
    for _ in range(FIDELITY_STATES):
        T_now, width = env.anchor_pose().copy(), _width(env)
        cands = []
        for _ in range(CANDIDATES):
            d = rng.normal(size=3)
            cands.append(line_action(T_now, rng.uniform(0.05, 0.6) * d / np.linalg.norm(d),
                                     rng.uniform(-0.6, 0.6, 3), width))
        A = np.stack(cands)
        with torch.no_grad():
            predicted = env.tracking_cost(torch.as_tensor(A, dtype=torch.float64)).numpy().astype(float)
        realized = [1000 * float(copy.deepcopy(env).step(a)[-1]["tracking_error"]) for a in A]
        states.append({"predicted": predicted.tolist(), "realized_mm": realized,
                       "spearman": spearman(predicted, np.asarray(realized))})
        d = rng.normal(size=3)  # on to the next state: a slow move, as a policy's might be
        *_, terminated, truncated, _ = env.step(line_action(T_now, 0.1 * d / np.linalg.norm(d), np.zeros(3), width))
        if terminated or truncated:
            break
    rho = [s["spearman"] for s in states if not math.isnan(s["spearman"])]
    return {"states": states, "median_spearman": float(np.median(rho)) if rho else float("nan")}


def tracking_profile(env, seed: int) -> dict[str, Any]:
    """The three probes on one env (a task x embodiment pair) from the seeded start."""
    return {"hold_still": hold_still(env, seed), "speed_sweep": speed_sweep(env, seed),
            "cost_fidelity": cost_fidelity(env, seed)}
