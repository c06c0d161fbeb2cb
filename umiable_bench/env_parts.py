"""Parts of :class:`umiable_bench.env.UmiEnv`: a step's bookkeeping (the tracking errors from
the kept tcp poses, the arrays a frame reads, the controller statuses merged) and its copies
(:class:`EnvCopies`: what a pickle or deep copy keeps and how it is rebuilt, with the physics
state and generator it needs; env.py's module doc, "Copies", says what a copy is), and the
watch on the carried object (:class:`DropWatch`)."""
from __future__ import annotations

import math
from typing import Any

import mujoco
import numpy as np

from umiable_bench.embodiment import Embodiment
from umiable_bench.task import Task

_PHYSICS_STATE = mujoco.mjtState.mjSTATE_INTEGRATION


def _tracking_errors(p: np.ndarray, R: np.ndarray, p_ref: np.ndarray, R_ref: np.ndarray
                     ) -> tuple[list[float], list[float]]:
    """The position errors ``|p - p_ref|`` and the rotation errors ``|vee(M - M^T)| / 2``
    (``M = R_ref^T R``) of ticks ``(n, 3)``, ``(n, 3, 3)``: per tick the values of
    ``math.dist`` and of ``R_ref.T @ R`` (a stacked matmul makes each 3 x 3 product as the
    single one does) that the per-tick loop computes."""
    errs_p = list(map(math.dist, p.tolist(), p_ref.tolist()))
    M = np.matmul(R_ref.transpose(0, 2, 1), R)
    vee = np.stack([M[:, 2, 1] - M[:, 1, 2], M[:, 0, 2] - M[:, 2, 0], M[:, 1, 0] - M[:, 0, 1]], axis=1)
    errs_r = [0.5 * math.hypot(a, b, c) for a, b, c in vee.tolist()]
    return errs_p, errs_r


def _physics_state(m: mujoco.MjModel, d: mujoco.MjData) -> np.ndarray:
    """Everything ``mj_step`` reads: time, qpos, qvel, act, warm start, controls, applied
    forces, mocap poses, equality flags, user data."""
    out = np.empty(mujoco.mj_stateSize(m, _PHYSICS_STATE))
    mujoco.mj_getState(m, d, out, _PHYSICS_STATE)
    return out


def _generator(state: dict) -> np.random.Generator:
    bit_generator = getattr(np.random, state["bit_generator"])()
    bit_generator.state = state
    return np.random.Generator(bit_generator)


def _merge_status(statuses: list[dict]) -> dict[str, Any]:
    """Summarise per-tick controller statuses: the worst one wins, with a count of non-ok ticks;
    numeric extras of the ok ticks (e.g. ``saturated_joints`` of the IK) keep their maximum,
    so a step that saturated a joint limit or speed says so."""
    bad = [s for s in statuses if s.get("status") != "ok"]
    extras: dict[str, Any] = {}
    for s in statuses:
        for k, v in s.items():
            if k != "status" and isinstance(v, (int, float)) and not isinstance(v, bool):
                extras[k] = max(extras.get(k, v), v)
    if not bad:
        return {"status": "ok", "ticks": len(statuses), **extras}
    return {**extras, **bad[-1], "ticks": len(statuses), "non_ok_ticks": len(bad)}


class EnvCopies:
    """:class:`umiable_bench.env.UmiEnv`'s pickling and deep copies: the snapshot, and the env
    rebuilt from it by replaying its episode."""

    def __getstate__(self) -> dict[str, Any]:
        """What a copy is rebuilt from (env.py's module doc, "Copies"); no MuJoCo, dm_control, solver
        or renderer object is in it."""
        return {
            "init": dict(self._init_args),
            "spec": self.spec,
            "episode": self._episode,
            "rng": None if self._np_random is None else self._np_random.bit_generator.state,
            "rng_seed": self._np_random_seed,
            "physics": _physics_state(self.model, self.data),
            "frames": list(self._frames),
            "render_frames": list(self._render_frames),
            "T_start": self._T_start, "time": self._time, "done": self._done,
            "steps": self._steps, "ticks": self._ticks, "record_frames": self.record_frames,
        }

    def __setstate__(self, state: dict[str, Any]) -> None:
        init = dict(state["init"])
        for k in ("task", "embodiment"):
            if isinstance(init[k], type):
                init[k] = init[k]()
        self.__init__(**init)
        self.spec = state["spec"]
        if state["episode"] is not None:
            self._replay(state["episode"])
        m, d = self.model, self.data
        physics = np.asarray(state["physics"])
        if not np.array_equal(_physics_state(m, d), physics):
            # the replay did not end where the original is (its state was set by hand): take
            # the original's state and recompute what follows from it
            mujoco.mj_setState(m, d, physics, _PHYSICS_STATE)
            mujoco.mj_forward(m, d)
        self._np_random = None if state["rng"] is None else _generator(state["rng"])
        self._np_random_seed = state["rng_seed"]
        self._episode = state["episode"]
        self._frames.clear()
        self._frames.extend(state["frames"])
        self._render_frames = list(state["render_frames"])
        self._set_start(np.array(state["T_start"]))
        self._time, self._done, self._steps, self._ticks = state["time"], state["done"], state["steps"], state["ticks"]
        self.record_frames = state["record_frames"]

    def _replay(self, episode: dict[str, Any]) -> None:
        """Reset as the original's last reset did and step its actions (nothing rendered for
        video, no frames recorded: those come from the snapshot)."""
        record, self.record_frames, self._replaying = self.record_frames, False, True
        try:
            if episode["rng_before"] is not None:
                self._np_random = _generator(episode["rng_before"])
            self.reset(seed=episode["seed"], options=episode["options"])
            for a in episode["actions"]:
                try:
                    self.step(a)
                except Exception:  # noqa: BLE001  the original's step raised here too
                    pass
        finally:
            self.record_frames, self._replaying = record, False


# a gripper commanded open by more than this past its width on the object let it go on purpose
RELEASE_MARGIN = 0.005  # m


class DropWatch:
    """Whether the task's carried object (:meth:`Task.carried`) fell out of the gripper: held
    (both fingers touching it) at one step's end and not at the next, while the gripper's
    command at that end was not opened past its width on the object by :data:`RELEASE_MARGIN`
    (a release the policy did not ask for). The first drop of an episode is kept: what it
    dropped and when (``dropped``, ``dropped_at`` in the step's info from then on)."""

    def __init__(self, task: Task, finger_geoms: np.ndarray) -> None:
        self.carried = task.carried()
        self.fingers = [int(g) for g in np.ravel(finger_geoms)]
        self.reset()

    def reset(self) -> None:
        self.held_width: float | None = None  # the gripper's width while it last held the object
        self.dropped_at: float | None = None

    def update(self, model: mujoco.MjModel, data: mujoco.MjData, t: float, width: float, command: float) -> None:
        """After a step that ended at ``t`` with the gripper at ``width``, commanded to ``command``."""
        from umiable_bench.scene import in_contact

        if self.carried is None:
            return
        held = all(in_contact(model, data, [f], [self.carried[1]]) for f in self.fingers)
        if held:
            self.held_width = width
            return
        if self.held_width is not None and self.dropped_at is None and command <= self.held_width + RELEASE_MARGIN:
            self.dropped_at = t
        self.held_width = None

    def info(self) -> dict[str, Any]:
        return {} if self.dropped_at is None else {"dropped": self.carried[0], "dropped_at": self.dropped_at}


class StageWatch:
    """When the episode first reached each of the task's stages (:meth:`Task.stages`), in sim
    seconds at a step's end, or None while not yet: ``stages`` in the step's info, for a task
    that has stages."""

    def __init__(self, task: Task) -> None:
        self.task = task
        self.reached: dict[str, float | None] = {}

    def reset(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        self.reached = {k: None for k in self.task.stages(model, data)}

    def update(self, model: mujoco.MjModel, data: mujoco.MjData, t: float) -> None:
        if any(v is None for v in self.reached.values()):
            for k, done in self.task.stages(model, data).items():
                if done and self.reached.get(k) is None:
                    self.reached[k] = t

    def info(self) -> dict[str, Any]:
        return {"stages": dict(self.reached)} if self.reached else {}
