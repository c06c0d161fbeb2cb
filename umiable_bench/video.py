"""Rollout videos that play at real speed.

An env made with ``render_mode="rgb_array_list"`` renders its overview camera every
``1 / render_fps`` s of simulated time while a step runs (25 fps by default; one reset frame,
then 20 per 0.8 s step), and ``render()`` hands over the frames since the last call. Written
at ``env.metadata["render_fps"]`` they play at real speed:

- :class:`RecordVideo` is Gymnasium's ``RecordVideo`` (same arguments, triggers and file
  names) keeping every frame of such a list; Gymnasium's own keeps the last frame of each,
  one per 0.8 s step. Like Gymnasium's, it holds a video's frames in memory until it ends.
- :func:`record_episode` plays one episode of an agent (the scripted demonstration replay,
  for now) and streams the frames to an mp4 as they come (``umiable video``).

Gymnasium's ``RecordVideo`` on an ``render_mode="rgb_array"`` env works too: that env's
``metadata["render_fps"]`` is 1.25, one picture per step, so the video plays at real speed,
but choppy.

The mp4s are H.264 (yuv420p) written by the ffmpeg that ``imageio-ffmpeg`` ships.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any, Callable

import gymnasium as gym
import numpy as np
from gymnasium.wrappers import RecordVideo as _GymRecordVideo



class RecordVideo(_GymRecordVideo):
    """``gymnasium.wrappers.RecordVideo`` that records every frame of an ``rgb_array_list``
    render (all the frames of a step), so a video of an env made with
    ``render_mode="rgb_array_list"`` plays at real speed, smoothly::

        env = gym.make("umiable/PegInHole-UR10e-v0", render_mode="rgb_array_list")
        env = RecordVideo(env, "videos", episode_trigger=lambda ep: True)

    The fps is the env's ``metadata["render_fps"]`` unless ``fps`` is given. The frames it
    captures are not handed out again by ``render()``.
    """

    def _capture_frame(self) -> None:
        assert self.recording, "Cannot capture a frame, recording wasn't started."
        frame = self.env.render()
        frames = frame if isinstance(frame, list) else [frame]
        if frames and all(isinstance(f, np.ndarray) for f in frames):
            self.recorded_frames.extend(frames)
        elif frames:
            self.stop_recording()
            gym.logger.warn("Recording stopped: expected render() to return numpy arrays, "
                            f"got {[type(f).__name__ for f in frames]}")


class _Mp4Writer:
    """Streams RGB frames to an H.264 mp4, written to a temporary file beside ``path`` and
    renamed onto it when closed (a failed run leaves no truncated video)."""

    def __init__(self, path: Path, fps: float, size: tuple[int, int]) -> None:
        import imageio_ffmpeg

        w, h = size
        if w % 2 or h % 2:
            raise ValueError(f"an H.264 video needs an even width and height, got {w} x {h}")
        self.path, self.fps, self.n_frames = Path(path), fps, 0
        fd, tmp = tempfile.mkstemp(suffix=".mp4", prefix=f".{self.path.name}.", dir=self.path.parent)
        os.close(fd)
        self._tmp = Path(tmp)
        self._gen = imageio_ffmpeg.write_frames(str(self._tmp), (w, h), fps=fps, codec="libx264",
                                                pix_fmt_out="yuv420p", quality=7, macro_block_size=2,
                                                ffmpeg_log_level="error")
        self._gen.send(None)
        self._size = (h, w, 3)

    def write(self, frame: np.ndarray) -> None:
        if frame.shape != self._size or frame.dtype != np.uint8:
            raise ValueError(f"frame {frame.shape} {frame.dtype} is not {self._size} uint8")
        self._gen.send(np.ascontiguousarray(frame))
        self.n_frames += 1

    def close(self, keep: bool = True) -> None:
        try:
            self._gen.close()
        finally:
            if keep and self.n_frames:
                umask = os.umask(0)
                os.umask(umask)
                os.chmod(self._tmp, 0o666 & ~umask)  # mkstemp made it private
                os.replace(self._tmp, self.path)
            else:
                self._tmp.unlink(missing_ok=True)


class _StreamFrames(gym.Wrapper):
    """Hands every frame the env renders (``rgb_array_list``) to ``sink`` after each reset
    and step."""

    def __init__(self, env: gym.Env, sink: Callable[[np.ndarray], None]) -> None:
        super().__init__(env)
        self._sink = sink

    def _drain(self) -> None:
        for f in self.env.render():
            self._sink(f)

    def reset(self, **kwargs):
        out = self.env.reset(**kwargs)
        self._drain()
        return out

    def step(self, action):
        out = self.env.step(action)
        self._drain()
        return out


def record_episode(task: str, embodiment: str, seed: int, out: str | Path, *, agent: str = "replay",
                   agent_params: dict[str, Any] | None = None, fps: int | None = None, width: int = 640,
                   height: int = 480, max_steps: int | None = None, anchor: Any = None) -> dict[str, Any]:
    """Play one episode of the registered ``agent`` (made with ``agent_params``: EADP's
    ``guidance_scale``, a ``checkpoint``, ...) on ``task`` x ``embodiment`` from ``seed``, the
    episode the evaluator runs for that seed, and write its video to ``out`` (mp4; its folder
    is made if need be), at real speed: ``fps`` frames per simulated second (the env's
    ``render_fps``, 25 by default). ``max_steps`` ends the episode early (0.8 s a step).
    ``anchor``: the deployment's :class:`~umiable_bench.anchor.Anchor` (default the measured one).
    Returns a summary: success, simulated time, steps, frames, fps, path."""
    from umiable_bench import registry
    from umiable_bench.env import RENDER_FPS

    from umiable_bench import agent as agent_mod

    if agent not in agent_mod.AGENTS:
        raise ValueError(f"unknown agent {agent!r}; known agents: {agent_mod.agent_names()}")
    if max_steps is not None and (not isinstance(max_steps, int) or max_steps < 1):
        raise ValueError(f"max_steps must be a positive int, got {max_steps!r}")
    out = Path(out)
    if out.suffix.lower() != ".mp4":
        raise ValueError(f"the video must be an .mp4 file, got {str(out)!r}")
    if out.parent.exists() and not out.parent.is_dir():
        raise NotADirectoryError(f"{str(out.parent)!r} is a file, not a folder for the video")
    made = agent_mod.make_agent(agent, **(agent_params or {}))
    prepare = getattr(made, "prepare", None)
    if prepare is not None:  # a checkpoint that does not load fails before anything is written
        prepare(task)
    out.parent.mkdir(parents=True, exist_ok=True)
    from umiable_bench.anchor import env_kwargs

    env = registry.make(task, embodiment, render_mode="rgb_array_list", render_fps=fps or RENDER_FPS,
                        render_width=width, render_height=height,
                        **(env_kwargs(anchor.config()) if anchor is not None else {}))
    fps = env.metadata["render_fps"]
    writer = _Mp4Writer(out, fps, (width, height))
    ok = False
    try:
        wrapped: gym.Env = _StreamFrames(env, writer.write)
        if max_steps is not None:
            wrapped = gym.wrappers.TimeLimit(wrapped, max_steps)
        r = agent_mod.run_episode(wrapped, made, seed)
        ok = True
    finally:
        writer.close(keep=ok)
        env.close()
    return {"task": task, "embodiment": embodiment, "seed": int(seed), "agent": agent,
            "success": bool(r.success), "failure": r.failure or "", "sim_time": float(r.sim_time),
            "steps": int(r.steps), "frames": writer.n_frames, "fps": fps, "out": str(out)}


def video_info(path: str | Path) -> dict[str, Any]:
    """Frame count (by decoding), fps, duration and size of a video file."""
    import imageio_ffmpeg

    reader = imageio_ffmpeg.read_frames(str(path))
    meta = reader.__next__()
    n = sum(1 for _ in reader)
    return {"frames": n, "fps": float(meta["fps"]), "duration": float(meta["duration"]),
            "size": tuple(meta["size"])}
