"""UmiEnv: one Task and one Embodiment behind the Gymnasium API.

Action: ``(16, 10)``, the EE reference trajectory in UMI's relative form. Waypoint ``k`` is the
tcp pose at ``t_k = (k + 1) * 0.1 s`` relative to the tcp pose when ``step`` is called
(``inv(T_now) @ T_ref``), as position (3, metres) + rot6d (6, the first two *columns* of the
rotation matrix) + gripper width (1, metres). One step executes the first 8 waypoints
(0.8 s) with the embodiment's 50 Hz controller, which sees all 16 as look-ahead.

Action checks (:func:`check_action_values`, shared by ``step`` and ``tracking_cost``): wrong
shape, NaN or inf, a position coordinate beyond ``POSITION_BOUND`` (the action space's
+-1 m) and a rot6d whose columns are degenerate (zero or parallel) are a ``ValueError``; a
non-orthonormal but well-defined rot6d is orthonormalised by Gram-Schmidt (what a diffusion
policy's output needs). Gripper widths within ``WIDTH_CLIP_MARGIN`` of ``[0, 0.08]`` are
clipped into it; further out is an error, since it means the action is in the wrong units.

Observation (``obs_mode="state"``), each key stacked over the last ``n_obs_steps`` 10 Hz frames
(oldest first): ``ee_pos`` (tcp position relative to the episode start pose, in the start
frame), ``ee_rot6d`` (tcp rotation relative to the start), ``gripper_width``, ``keypoints``
(task keypoints in the current tcp frame). ``obs_mode="rgb"`` adds ``wrist_rgb``.

Episode length: the task's time limit (50-70 s) is ``spec.max_episode_steps`` env steps of
0.8 s (:func:`umiable_bench.registry.max_episode_steps`); ``gym.make`` adds Gymnasium's
``TimeLimit`` with it, and the env truncates at that same step on its own.

Rendering (the ``"overview"`` camera, ``render_width`` x ``render_height``):
``render_mode="rgb_array_list"`` renders a frame every ``1 / render_fps`` s of simulated time
(25 fps by default; 50, 25, 10 or 5) while a step runs, plus one at reset, and ``render()``
returns the frames since the last ``render()`` or ``reset`` (Gymnasium's ``*_list``
convention): written at ``metadata["render_fps"]`` they play at real speed.
:class:`umiable_bench.video.RecordVideo` (Gymnasium's ``RecordVideo`` keeping every frame of a
list) and ``umiable video`` do that. ``render_mode="rgb_array"`` renders the current state, so
Gymnasium's own ``RecordVideo`` gets one frame per 0.8 s step: for it ``metadata["render_fps"]``
is 1.25 and its videos play at real speed, one picture per step.

Copies: an env pickles and deep-copies. It is rebuilt from its task and embodiment (names, or
the classes of the instances it was given, made with no arguments) and keyword arguments,
then its episode is replayed (the reset's seed and RNG state and every action since, which
restores the controllers' solver warm starts, which cannot be serialised), then the physics
state, the RNG, the counters and the observation and render frame history are set from the
snapshot. Stepping a copy gives exactly what stepping the original gives; a copy costs a
replay of the episode so far.
"""
from __future__ import annotations

import math
from collections import deque
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
import torch
from gymnasium import spaces

from umiable_bench import geometry as geo
from umiable_bench import registry
# the action's bounds and checks (module doc), kept in their own module; importers read them here
from umiable_bench.actions import MAX_WIDTH, POSITION_BOUND, WIDTH_CLIP_MARGIN, check_action_values  # noqa: F401
from umiable_bench.actions import clearly_valid as _clearly_valid
from umiable_bench.anchor import (ANCHOR_CAP, ANCHOR_ROTATION_CAP, Anchor, anchor_offset, pull_back, reexpress,
                                  reexpress_t)
from umiable_bench.action_kernels import STATE_OK, tick_end
from umiable_bench.embodiment import Embodiment, check_gradient_mode
from umiable_bench.env_parts import DropWatch, EnvCopies, StageWatch, _merge_status, _tracking_errors
from umiable_bench.reference import CONTROL_DT, POLICY_DT, Reference
from umiable_bench.scene import PHYSICS_TIMESTEP, Arena
from umiable_bench.task import Task

PREDICTION_HORIZON = 16
ACTION_HORIZON = 8
ACTION_DIM = 10
SUBSTEPS = int(round(CONTROL_DT / PHYSICS_TIMESTEP))
TICKS_PER_WAYPOINT = int(round(POLICY_DT / CONTROL_DT))
SETTLE_TIME = 0.3
OBS_MODES = ("state", "rgb")
RENDER_MODES = ("rgb_array", "rgb_array_list")
RENDER_FPS = 25  # frames per simulated second of rgb_array_list (the default)
RENDER_FPS_CHOICES = (50, 25, 10, 5)  # a whole number of control ticks per frame, of frames per step
_MAX_QVEL = 1e3
_BAD_STATE_WARNINGS = ((mujoco.mjtWarning.mjWARN_BADQPOS, "position"),
                       (mujoco.mjtWarning.mjWARN_BADQVEL, "velocity"),
                       (mujoco.mjtWarning.mjWARN_BADQACC, "acceleration"))


class UmiEnv(EnvCopies, gym.Env):
    """A task x embodiment pair. Build with ``gym.make("umiable/<Task>-<Embodiment>-v0")``."""

    # render_fps: the rate of rgb_array_list frames; an rgb_array env says 1.25 (one per step)
    metadata = {"render_modes": list(RENDER_MODES), "render_fps": RENDER_FPS}

    def __init__(self, task: str | Task, embodiment: str | Embodiment, *, obs_mode: str = "state",
                 n_obs_steps: int = 2, image_size: int = 96, render_mode: str | None = None,
                 record_frames: bool = False, render_fps: int = RENDER_FPS, render_width: int = 640,
                 render_height: int = 480, anchor: str = "measured", anchor_cap: float = ANCHOR_CAP,
                 anchor_rotation_cap: float | None = ANCHOR_ROTATION_CAP, **unknown: Any) -> None:
        if unknown:
            raise TypeError(f"UmiEnv got unknown keyword(s) {sorted(unknown)}; accepted: obs_mode, "
                            "n_obs_steps, image_size, render_mode, record_frames, render_fps, "
                            "render_width, render_height, anchor, anchor_cap, anchor_rotation_cap")
        self.anchor = Anchor(anchor, anchor_cap, anchor_rotation_cap)  # umiable_bench.anchor
        if obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode {obs_mode!r} is not one of {OBS_MODES}")
        if not isinstance(n_obs_steps, int) or n_obs_steps < 1:
            raise ValueError(f"n_obs_steps must be a positive int, got {n_obs_steps!r}")
        if not isinstance(image_size, int) or not 16 <= image_size <= 1024:
            raise ValueError(f"image_size must be an int in [16, 1024], got {image_size!r}")
        if render_mode not in (None, *RENDER_MODES):
            raise ValueError(f"render_mode {render_mode!r} is not one of {(None, *RENDER_MODES)}")
        if render_fps not in RENDER_FPS_CHOICES or isinstance(render_fps, bool):
            raise ValueError(f"render_fps must be one of {RENDER_FPS_CHOICES}, got {render_fps!r}")
        for k, v in (("render_width", render_width), ("render_height", render_height)):
            if not isinstance(v, int) or isinstance(v, bool) or not 16 <= v <= 4096:
                raise ValueError(f"{k} must be an int in [16, 4096], got {v!r}")
        # what __setstate__ rebuilds from: registered names, else the instances' classes
        self._init_args = {
            "task": task if isinstance(task, str) else type(task),
            "embodiment": embodiment if isinstance(embodiment, str) else type(embodiment),
            "obs_mode": obs_mode, "n_obs_steps": n_obs_steps, "image_size": image_size,
            "render_mode": render_mode, "record_frames": record_frames, "render_fps": render_fps,
            "render_width": render_width, "render_height": render_height, "anchor": anchor,
            "anchor_cap": anchor_cap, "anchor_rotation_cap": anchor_rotation_cap}
        self.task: Task = registry.make_task(task) if isinstance(task, str) else task
        self.embodiment: Embodiment = registry.make_embodiment(embodiment) if isinstance(embodiment, str) else embodiment
        self.obs_mode, self.n_obs_steps, self.image_size = obs_mode, n_obs_steps, image_size
        self.render_mode, self.record_frames = render_mode, record_frames
        self.render_fps, self.render_width, self.render_height = render_fps, render_width, render_height
        self.metadata = {**self.metadata,
                         "render_fps": 1.0 / registry.STEP_DURATION if render_mode == "rgb_array" else render_fps}
        self._ticks_per_frame = int(round(1.0 / (render_fps * CONTROL_DT)))

        arena = Arena(self.task.arena_config)
        self.task.build(arena)
        self.embodiment.build(arena, self.task.name)
        self.model = arena.compile()
        self.data = mujoco.MjData(self.model)
        self.embodiment.bind(self.model, self.data)
        self.task.bind(self.model, self.data, self.embodiment.gripper.geoms)
        self.gripper = self.embodiment.gripper
        # the tcp's pose after each tick of a step (action_kernels.tick_end), for its tracking errors
        n_ticks = ACTION_HORIZON * TICKS_PER_WAYPOINT
        self._tick_p, self._tick_R = np.zeros((n_ticks, 3)), np.zeros((n_ticks, 9))
        self._warnings = np.array([w for w, _ in _BAD_STATE_WARNINGS], dtype=np.int64)
        self._warning_number = self.data.warning.number  # a view: mj_step updates it
        # load (or compile) the step's kernels now, not in its first call
        self._tick_end(0)
        _clearly_valid(np.zeros((1, PREDICTION_HORIZON, ACTION_DIM)))
        self._renderer: mujoco.Renderer | None = None
        self._viewer_renderer: mujoco.Renderer | None = None

        H, K = PREDICTION_HORIZON, self.task.n_keypoints
        low = np.tile(np.r_[[-POSITION_BOUND] * 3, [-1.0] * 6, 0.0], (H, 1)).astype(np.float32)
        high = np.tile(np.r_[[POSITION_BOUND] * 3, [1.0] * 6, MAX_WIDTH], (H, 1)).astype(np.float32)
        self.action_space = spaces.Box(low, high, dtype=np.float32)
        n = n_obs_steps
        obs = {
            "ee_pos": spaces.Box(-10.0, 10.0, (n, 3), np.float32),
            "ee_rot6d": spaces.Box(-1.0, 1.0, (n, 6), np.float32),
            "gripper_width": spaces.Box(0.0, MAX_WIDTH, (n, 1), np.float32),
            "keypoints": spaces.Box(-10.0, 10.0, (n, K, 3), np.float32),
        }
        if obs_mode == "rgb":
            obs["wrist_rgb"] = spaces.Box(0, 255, (n, image_size, image_size, 3), np.uint8)
        self.observation_space = spaces.Dict(obs)
        self._frames: deque = deque(maxlen=n)
        self._set_start(np.eye(4))
        self._time = 0.0
        self._done = False
        self._steps = self._ticks = 0  # env steps and control ticks since reset
        self.max_episode_steps = registry.max_episode_steps(self.task.time_limit)
        self._render_frames: list[np.ndarray] = []  # rgb_array_list frames not yet returned
        self._episode: dict[str, Any] | None = None  # what a copy replays (see __getstate__)
        self._replaying = False
        self._last_ref: Reference | None = None  # the last chunk's reference (the commanded anchor's)
        self._drops = DropWatch(self.task, self.gripper.finger_geoms)  # the carried object's fall, if any
        self._stages = StageWatch(self.task)  # when each of the task's stages was first reached

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        # a reset without a seed draws from the generator as it is: a copy replays it from there
        rng_before = None if seed is not None else self.np_random.bit_generator.state
        super().reset(seed=seed)
        self._episode = {"seed": seed, "options": options, "rng_before": rng_before, "actions": []}
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        init = self.task.reset(m, d, self.np_random)
        self.embodiment.reset(m, d, init.T_ee, self.np_random)
        self.gripper.set_width(d, init.width)
        mujoco.mj_forward(m, d)
        self.task.after_robot_reset(m, d, self.embodiment.ee_pose(d))
        mujoco.mj_forward(m, d)
        # Let contacts and grasps settle with the controller holding the start pose.
        hold = self._hold_reference(init.command)
        for i in range(int(round(SETTLE_TIME / CONTROL_DT))):
            self.embodiment.control(m, d, hold, 0.0)
            self.gripper.command(d, init.command)
            self.embodiment.physics_step(m, d, SUBSTEPS)
        d.time = 0.0
        self._time = 0.0
        self._done = False
        self._steps = self._ticks = 0
        self._last_ref = None
        self._drops.reset()
        self._stages.reset(m, d)
        self._render_frames = []
        if self.render_mode == "rgb_array_list" and not self._replaying:
            self._render_frames.append(self._render_overview())
        self._set_start(self.embodiment.ee_pose(d))
        self._frames.clear()
        frame = self._frame(render=self.obs_mode == "rgb")
        for _ in range(self.n_obs_steps):
            self._frames.append(frame)
        info = {"success": False, "time": 0.0, **self.task.state_summary(m, d)}
        return self._observation(), info

    def step(self, action):
        """Execute the first 8 waypoints of ``action`` (module doc): per 50 Hz tick the
        controller, the fingers, the physics and the state check; per waypoint a frame and the
        task's success."""
        self._require_reset("step")
        if self._done:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        a = self.validate_action(action)
        if self._episode is not None:
            self._episode["actions"].append(a)
        m, d = self.model, self.data
        T_meas = self.embodiment.ee_pose(d)
        T_now = self.anchor_pose(T_meas)
        ref = Reference.from_action(T_now, a, self.gripper.width(d))
        self._last_ref, t_start = ref, self._time
        finger_cmd = self.gripper.finger_commands(ref.grid_widths)
        statuses: list[dict] = []
        recorded: list[dict] = []
        success, failure, n_ok = False, None, 0
        for k in range(ACTION_HORIZON):
            for i in range(k * TICKS_PER_WAYPOINT, (k + 1) * TICKS_PER_WAYPOINT):
                failure = self._tick(ref, i, finger_cmd, statuses)
                if failure:
                    break
                n_ok += 1
            if failure:
                break
            self._time += POLICY_DT
            self._frames.append(self._frame(render=self.obs_mode == "rgb"))
            if self.record_frames:
                recorded.append(self._recorded_frame(ref, k))
            if self.task.success(m, d):
                success = True
                break
        self._steps += 1
        # the same step as spec.max_episode_steps (Gymnasium's TimeLimit) truncates at
        truncated = (not success and failure is None) and self._steps >= self.max_episode_steps
        terminated = success or failure is not None
        self._done = terminated or truncated
        info = self._step_info(ref, n_ok, statuses, success, t_start)
        if not self.anchor.measured:  # how far this step's anchor sat from the measured tcp
            info["anchor_offset"], info["anchor_rotation_offset"] = anchor_offset(T_now, T_meas)
        if failure:
            info["failure"] = failure
        if self.record_frames:
            info["frames"] = recorded
        return self._observation(), float(success), terminated, truncated, info

    def _tick(self, ref: Reference, i: int, finger_cmd: np.ndarray, statuses: list[dict]) -> str | None:
        """Control tick ``i`` of a step, ending at point ``i + 1`` of the reference's 50 Hz grid:
        the controller, the fingers' command, the physics, then the state check (which keeps
        the tcp's pose for the step's tracking errors). Returns the failure, if any."""
        m, d = self.model, self.data
        statuses.append(self.embodiment.control(m, d, ref, i * CONTROL_DT))
        d.ctrl[self.gripper.actuators] = finger_cmd[i + 1]
        self.embodiment.physics_step(m, d, SUBSTEPS)
        code, vmax = self._tick_end(i)
        failure = self.embodiment.failure(m, d) if code == STATE_OK else self._fault(code, vmax)
        if failure is None:
            self._ticks += 1
            if (self.render_mode == "rgb_array_list" and not self._replaying
                    and self._ticks % self._ticks_per_frame == 0):
                self._render_frames.append(self._render_overview())
        return failure

    def _tick_end(self, i: int) -> tuple[int, float]:
        """The state check after tick ``i`` (``action_kernels.tick_end``), which copies the tcp
        site's pose (what ``Embodiment.ee_pose`` reads) into the step's buffers."""
        d = self.data
        return tick_end(self._warning_number, self._warnings, d.qpos, d.qvel, _MAX_QVEL, d.site_xpos, d.site_xmat,
                        self.gripper.tcp_site, i, self._tick_p, self._tick_R)

    def _recorded_frame(self, ref: Reference, k: int) -> dict[str, Any]:
        """What ``record_frames`` keeps of waypoint ``k``: its frame, the tcp's pose and the
        reference's pose and width there."""
        p_ref, R_ref = ref.pose_at((k + 1) * POLICY_DT)
        return {**self._frames[-1], "time": self._time, "ee_pose_world": self.embodiment.ee_pose(self.data),
                "ref_pose_world": geo.make_pose(p_ref, R_ref), "ref_width": ref.width_at((k + 1) * POLICY_DT)}

    def _step_info(self, ref: Reference, n_ok: int, statuses: list[dict], success: bool,
                   t_start: float) -> dict[str, Any]:
        """A step's ``info``: success, time, the tracking errors of its ``n_ok`` ticks that ran
        without a failure, the controller's merged status, the task's state, the drop and
        stage watches."""
        m, d = self.model, self.data
        errs_p, errs_r = _tracking_errors(self._tick_p[:n_ok], self._tick_R[:n_ok].reshape(n_ok, 3, 3),
                                          ref.grid_positions[1:n_ok + 1], ref.grid_rotations[1:n_ok + 1])
        info: dict[str, Any] = {
            "success": success,
            "time": self._time,
            "tracking_error": float(np.mean(errs_p)) if errs_p else float("nan"),
            "tracking_error_max": float(np.max(errs_p)) if errs_p else float("nan"),
            "rotation_error": float(np.mean(errs_r)) if errs_r else float("nan"),
            "controller": _merge_status(statuses),
            **self.task.state_summary(m, d),
        }
        self._drops.update(m, d, self._time, self.gripper.width(d), ref.width_at(self._time - t_start))
        info.update(self._drops.info())
        self._stages.update(m, d, self._time)
        info.update(self._stages.info())
        return info

    def render(self):
        """``rgb_array``: the current overview image ``(H, W, 3)`` uint8. ``rgb_array_list``:
        the frames rendered since the last ``render()`` or ``reset`` (every ``1/render_fps`` s
        of simulated time), oldest first; an empty list if there are none. ``None`` without a
        render mode."""
        if self.render_mode == "rgb_array":
            return self._render_overview()
        if self.render_mode == "rgb_array_list":
            frames, self._render_frames = self._render_frames, []
            return frames
        return None

    def _render_overview(self) -> np.ndarray:
        if self._viewer_renderer is None:
            self._viewer_renderer = mujoco.Renderer(self.model, self.render_height, self.render_width)
        self._viewer_renderer.update_scene(self.data, "overview")
        return self._viewer_renderer.render().copy()

    def close(self):
        for r in (self._renderer, self._viewer_renderer):
            if r is not None:
                r.close()
        self._renderer = self._viewer_renderer = None

    # ------------------------------------------------------------------ EADP hook
    def tracking_cost(self, actions: torch.Tensor, gradient: str = "exact") -> torch.Tensor:
        """``L_track`` of a batch of relative actions ``[B, 16, 10]`` from the current state.

        Each action is checked as ``step`` checks one (:func:`check_action_values`); a tensor
        that is not floating point is a ``TypeError``, a call before ``reset`` a ``RuntimeError``.
        Under the commanded anchor the actions are the anchored ones ``step`` would run, re-expressed
        relative to the measured tcp that the embodiment's cost starts from
        (:func:`~umiable_bench.anchor.reexpress_t`).
        """
        if not isinstance(actions, torch.Tensor):
            raise TypeError(f"actions must be a torch.Tensor [B, 16, 10], got {type(actions).__name__}")
        if not actions.is_floating_point():
            raise TypeError(f"actions must be a floating-point tensor (float32 or float64), got {actions.dtype}")
        if actions.ndim != 3 or tuple(actions.shape[1:]) != (PREDICTION_HORIZON, ACTION_DIM):
            raise ValueError(f"actions must have shape [B, {PREDICTION_HORIZON}, {ACTION_DIM}], "
                             f"got {list(actions.shape)}")
        check_gradient_mode(gradient)
        self._require_reset("tracking_cost")
        check_action_values(actions.detach().to("cpu", torch.float64).numpy(), "actions")
        T_delta = self._anchor_delta()
        if T_delta is not None:
            actions = reexpress_t(actions, T_delta)
        return self.embodiment.tracking_cost(self.model, self.data, actions, gradient=gradient)

    def anchor_pose(self, T_measured: np.ndarray | None = None) -> np.ndarray:
        """The pose the next action is anchored at (:mod:`umiable_bench.anchor`): the measured
        tcp pose, or under the commanded anchor the last chunk's reference at this instant
        held within the caps of it."""
        T_meas = self.embodiment.ee_pose(self.data) if T_measured is None else T_measured
        ref = self._last_ref
        if self.anchor.measured or ref is None:
            return T_meas
        p, R = ref.pose_at(ACTION_HORIZON * POLICY_DT)  # where this step began, 8 waypoints in
        return self.anchor.pose(T_meas, geo.make_pose(p, R))

    def _anchor_delta(self) -> np.ndarray | None:
        """``inv(T_measured) @ T_anchor``, or None where the anchor is the measured pose."""
        if self.anchor.measured or self._last_ref is None:
            return None
        T_meas = self.embodiment.ee_pose(self.data)
        return geo.pose_inv(T_meas) @ self.anchor_pose(T_meas)

    def tracking_cost_grad(self, actions: np.ndarray, gradient: str = "exact") -> tuple[np.ndarray, np.ndarray]:
        """:meth:`tracking_cost` and its gradient with respect to ``actions`` in numpy: float64
        ``actions (B, 16, 10)`` -> ``(cost (B,), gradient (B, 16, 10))``, the embodiment's
        ``tracking_cost_grad`` (its adjoint, or autograd's through its torch cost:
        ``Embodiment.gradient_by``). The checks are :meth:`tracking_cost`'s."""
        check_gradient_mode(gradient)
        a = self._checked_cost_input(actions, "tracking_cost_grad")
        T_delta = self._anchor_delta()
        if T_delta is None:
            return self.embodiment.tracking_cost_grad(self.model, self.data, a, gradient=gradient)
        cost, grad = self.embodiment.tracking_cost_grad(self.model, self.data, reexpress(a, T_delta), gradient=gradient)
        return cost, pull_back(grad, T_delta)

    def tracking_cost_knots(self, actions: np.ndarray) -> np.ndarray:
        """:meth:`tracking_cost_grad`'s cost per knot (the waypoints, 0.1 s apart): float64
        ``actions (B, 16, 10)`` -> ``(B, 16)``, adding up to the cost
        (``Embodiment.tracking_cost_knots``; its weights are ``Embodiment.knot_weights``). The
        checks are :meth:`tracking_cost`'s."""
        a = self._checked_cost_input(actions, "tracking_cost_knots")
        T_delta = self._anchor_delta()
        return self.embodiment.tracking_cost_knots(self.model, self.data, a if T_delta is None
                                                   else reexpress(a, T_delta))

    def _checked_cost_input(self, actions: np.ndarray, what: str) -> np.ndarray:
        """The numpy cost methods' checks: float64 ``(B, 16, 10)``, valid values, after a reset."""
        a = np.asarray(actions)
        if a.dtype != np.float64:
            raise TypeError(f"actions must be float64, got {a.dtype}")
        if a.ndim != 3 or tuple(a.shape[1:]) != (PREDICTION_HORIZON, ACTION_DIM):
            raise ValueError(f"actions must have shape [B, {PREDICTION_HORIZON}, {ACTION_DIM}], got {list(a.shape)}")
        self._require_reset(what)
        if not _clearly_valid(a):
            check_action_values(a, "actions")  # raises, naming the bad value (or passes, at a margin)
        return a

    # ------------------------------------------------------------------ helpers
    def validate_action(self, action) -> np.ndarray:
        """Check an action and return it as float64 ``(16, 10)`` (widths clipped, see module doc)."""
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (PREDICTION_HORIZON, ACTION_DIM):
            raise ValueError(f"action must have shape ({PREDICTION_HORIZON}, {ACTION_DIM}), got {a.shape}")
        if not _clearly_valid(a[None]):
            check_action_values(a)
        a = a.copy()
        a[:, 9] = np.clip(a[:, 9], 0.0, MAX_WIDTH)
        return a

    def _require_reset(self, what: str) -> None:
        if not self._frames:  # filled by reset (and kept by a copy of a reset env)
            raise RuntimeError(f"{what}() called before reset(); call reset() first")

    def _hold_reference(self, width: float) -> Reference:
        T = self.embodiment.ee_pose(self.data)
        return Reference(T, np.repeat(T[None], PREDICTION_HORIZON, axis=0), width,
                         np.full(PREDICTION_HORIZON, width))

    def _set_start(self, T: np.ndarray) -> None:
        """The episode's first tcp pose, which observations are relative to."""
        self._T_start = T
        self._T_start_inv = geo.pose_inv(T)

    def _fault(self, code: int, vmax: float) -> str | None:
        """The failure of a state for which ``action_kernels.state_fault`` gave ``code``
        (positive: a MuJoCo warning fired) and ``vmax`` (the largest speed), worded; else the
        embodiment's own (:meth:`Embodiment.failure`)."""
        d = self.data
        if code > 0:
            what = next(what for w, what in _BAD_STATE_WARNINGS if d.warning[w].number > 0)
            # MuJoCo has already reset the state to keep going; the episode is lost
            return f"simulation unstable: MuJoCo reported a bad {what} (and reset the state)"
        if not (math.isfinite(vmax) and math.isfinite(float(d.qpos.sum()))):
            return "simulation unstable: non-finite state"
        if vmax > _MAX_QVEL:
            return f"simulation unstable: |qvel| reached {vmax:.3g} (limit {_MAX_QVEL:g})"
        return self.embodiment.failure(self.model, d)

    def _frame(self, render: bool) -> dict[str, np.ndarray]:
        """The observation's frame of the current state."""
        m, d = self.model, self.data
        T = self.embodiment.ee_pose(d)
        T_rel = self._T_start_inv @ T  # geo.relative_pose(self._T_start, T)
        kp_world = self.task.keypoints(m, d)
        kp_ee = (kp_world - T[:3, 3]) @ T[:3, :3]
        width = self.gripper.width(d)
        # the values of geo.mat_to_rot6d and np.clip, without their wrappers' overhead (a frame
        # is made every 0.1 s of simulated time)
        frame = {
            "ee_pos": T_rel[:3, 3].astype(np.float32),
            "ee_rot6d": T_rel[:3, :2].T.astype(np.float32).reshape(6),  # [c0, c1]
            "gripper_width": np.array([min(max(width, 0.0), MAX_WIDTH)], dtype=np.float32),
            "keypoints": np.minimum(np.maximum(kp_ee, -10.0), 10.0).astype(np.float32),
        }
        if render:
            frame["wrist_rgb"] = self._render_wrist()
        return frame

    def _render_wrist(self) -> np.ndarray:
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, self.image_size, self.image_size)
        self._renderer.update_scene(self.data, self.gripper.camera)
        return self._renderer.render().copy()

    def _observation(self) -> dict[str, np.ndarray]:
        keys = list(self.observation_space.spaces)
        frames = list(self._frames)
        obs = {k: np.stack([f[k] for f in frames]) for k in keys}
        obs["ee_pos"] = np.clip(obs["ee_pos"], -10.0, 10.0)
        obs["ee_rot6d"] = np.clip(obs["ee_rot6d"], -1.0, 1.0)
        return obs

    @property
    def sim_time(self) -> float:
        return self._time
