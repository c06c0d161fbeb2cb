"""Record scripted demonstrations on the Oracle as a zarr replay buffer (DP / UMI layout).

One frame per 10 Hz tick, from t = 0 (after the reset's settle) to the end of the episode.
``data/`` keys (float32 unless said; README "The dataset store" has the exact meaning):
  ee_pos (3), ee_rot6d (6), gripper_width (1), keypoints (K, 3)
                    the env's observation of that frame (one frame, not the env's stack of 2)
  ee_pose_world (7)       measured tcp pose in the world: position + quaternion (wxyz)
  action_pose_world (7)   the demonstrator's planned tcp pose at that tick, same layout: the label
  command_pose_world (7)  the tcp pose it commanded: the plan, plus the offset of a ``dart`` style
  action_gripper_width (1) the commanded width
  time (1)                seconds since the episode start
  wrist_rgb (H, W, 3)     uint8, only with ``obs_mode="rgb"``
``meta/``: episode_ends, episode_seed, strategy (index into ``attrs["strategies"]``).
Only successful demonstrations are stored; the attrs say how many were attempted, and
``attrs["demo_style"]`` the demonstration style and its parameters
(:mod:`umiable_bench.tasks.perturb`: ``dart`` by default, ``clean`` as first written).
:func:`relative_action` turns a frame's absolute poses into the env's ``(16, 10)`` action.

Every finished episode is on disk as it finishes (``<out>.partial``, see
:mod:`umiable_bench.replay_buffer`), and the same call resumes an interrupted collection:
the seeds continue where they stopped and the result equals an uninterrupted run; on the
complete store it made, the same call says it is done.
"""
from __future__ import annotations

import contextlib
import signal
import sys
from pathlib import Path

import numpy as np

from umiable_bench import geometry as geo
from umiable_bench.signals import Interrupted, SignalHandlers

__all__ = ["collect", "episode_arrays", "relative_action", "CollectionInterrupted"]


class CollectionInterrupted(Interrupted):
    """A collection stopped by SIGINT or SIGTERM; the finished episodes are saved."""

    def __init__(self, signum: int, saved: int, path: Path) -> None:
        self.saved, self.path = int(saved), Path(path)
        super().__init__(signum, f": {saved} episode{'s' * (saved != 1)} saved in {path}; "
                         "rerun the same command to resume")


class _Stop(KeyboardInterrupt):
    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


class _Signals(SignalHandlers):
    """While active (main thread only), SIGINT and SIGTERM raise :class:`_Stop`; inside
    :meth:`hold` they wait until the block ends, so an episode's commit is never cut short."""

    def __init__(self) -> None:
        super().__init__()
        self._holding = False
        self._pending: int | None = None

    def handle(self, signum: int) -> None:
        if self._holding:
            self._pending = signum
        else:
            raise _Stop(signum)

    @contextlib.contextmanager
    def hold(self, last: bool = False):
        """Hold signals over the block; raise a held one after it, unless the block was the
        ``last`` piece of work (then the work is done and the signal has nothing to stop)."""
        self._holding = True
        try:
            yield
        finally:
            self._holding = False
        if self._pending is not None and not last:
            signum, self._pending = self._pending, None
            raise _Stop(signum)


# How the CLI spells the attrs that identify a collection.
_OPTION = {"task": "--task", "obs_mode": "--obs-mode", "seed_start": "--seed", "embodiment": "embodiment",
           "demo_style": "--style"}


def _style_flags(style) -> str:
    """The ``--style`` and ``--style-param`` flags that make a store's ``demo_style`` attribute
    (the parameters at their defaults left out; each value as Python reads it back exactly)."""
    from umiable_bench.tasks.perturb import DemoStyle

    if not isinstance(style, dict) or "name" not in style:  # "<unset>": a store from before styles
        return f"--style {style}"
    default = DemoStyle().to_attrs()
    flags = [f"--style {style['name']}"]
    for k, v in style.items():
        if k != "name" and v != default.get(k):
            value = ",".join(repr(float(x)) for x in v) if isinstance(v, (list, tuple)) else repr(v)
            flags.append(f"--style-param {k}={value}")
    return " ".join(flags)


def _flags(d: dict) -> str:
    """Collection attrs as the ``umiable collect`` flags that give them."""
    return " ".join(_style_flags(v) if k == "demo_style" else f"{_OPTION.get(k, k)} {v}" for k, v in d.items())


def _mismatch(e):
    """The writer's ResumeMismatchError in the words of ``umiable collect``'s options."""
    from umiable_bench.replay_writer import ResumeMismatchError

    return ResumeMismatchError(
        f"{e.path} holds an interrupted collection ({e.episodes} episode{'s' * (e.episodes != 1)} saved) "
        f"made with other settings: to resume it, rerun with {_flags(e.stored)} in place of "
        f"{_flags(e.requested)}; or delete {e.path} to start over", path=e.path, episodes=e.episodes,
        stored=e.stored, requested=e.requested)


def _finished(out: str | Path, identity: dict, episodes: int) -> dict | None:
    """The attrs of the complete store at ``out`` if this collection made it (the same
    identity, the same number of seeds), else None."""
    import json

    import zarr

    try:
        attrs = dict(zarr.open_group(str(out), mode="r").attrs)
    except Exception:  # noqa: BLE001 (nothing there, or not a store: the writer says what)
        return None
    want = json.loads(json.dumps(identity))  # as the store holds it
    if attrs.get("complete") is not True or attrs.get("episodes_attempted") != episodes \
            or any(attrs.get(k) != v for k, v in want.items()):
        return None
    return attrs


def _pq(T: np.ndarray) -> np.ndarray:
    p, q = geo.pose_to_pq(T)
    return np.concatenate([p, q]).astype(np.float32)


def episode_arrays(frames: list[dict], obs_keys: list[str], plan=None) -> dict[str, np.ndarray]:
    """A recorded episode's arrays. ``plan`` (the demonstrator's, when its hand was perturbed)
    gives the label ``action_pose_world``: the planned pose at each frame's time; without it
    the label is the commanded pose, which is then the plan."""
    out = {k: np.stack([f[k] for f in frames]) for k in obs_keys}
    out["ee_pose_world"] = np.stack([_pq(f["ee_pose_world"]) for f in frames])
    out["command_pose_world"] = np.stack([_pq(f["ref_pose_world"]) for f in frames])
    out["action_pose_world"] = out["command_pose_world"] if plan is None else \
        np.stack([_pq(plan.sample(f["time"])[0]) for f in frames])
    out["action_gripper_width"] = np.array([[f["ref_width"]] for f in frames], dtype=np.float32)
    out["time"] = np.array([[f["time"]] for f in frames], dtype=np.float32)
    return out


def relative_action(episode: dict[str, np.ndarray], i: int, horizon: int = 16) -> np.ndarray:
    """The env's relative action ``(horizon, 10)`` at frame ``i`` of a stored episode.

    Waypoint ``k`` is ``inv(T_now) @ T_ref[i + 1 + k]`` as position + rot6d (the first two
    columns of the rotation) + the commanded width ``action_gripper_width[i + 1 + k]``, with
    ``T_now`` the measured ``ee_pose_world[i]`` and ``T_ref`` the commanded
    ``action_pose_world``; frames past the episode's end repeat its last frame. The
    demonstrator's own action at the start of each env step (every 8th frame) is this, up to
    the float32 rounding of the store, wherever the episode has 16 frames left.
    """
    n = episode["ee_pose_world"].shape[0]
    if not -n <= i < n:
        raise IndexError(f"frame {i} out of range for an episode of {n} frames")
    i %= n
    pose = episode["ee_pose_world"][i].astype(np.float64)
    T_now = geo.pq_to_pose(pose[:3], pose[3:])
    j = np.minimum(np.arange(i + 1, i + 1 + horizon), n - 1)
    ref = episode["action_pose_world"][j].astype(np.float64)
    T_ref = geo.pq_to_pose(ref[:, :3], ref[:, 3:])
    rel = geo.pose_inv(T_now)[None] @ T_ref
    return np.concatenate([geo.pose_to_vec9(rel), episode["action_gripper_width"][j].astype(np.float64)],
                          axis=1)


def collect(task: str, episodes: int, out: str | Path, *, seed: int = 0, obs_mode: str = "state",
            embodiment: str = "Oracle", progress: bool = True, overwrite: bool = False,
            style=None) -> dict:
    """Run ``episodes`` demonstrations (seeds ``seed..seed+episodes-1``) and write the
    successful ones to ``out``. Returns a summary dict.

    ``style`` is a :class:`~umiable_bench.tasks.perturb.DemoStyle` (default: ``dart`` with its
    default parameters); ``DemoStyle("clean")`` records the demonstrator's plan as it executes
    it, as the stores were first made.

    Each finished episode is committed to ``<out>.partial`` at once; the store becomes
    ``out`` when the last seed is done. The same call after an interruption resumes: the
    seeds already attempted are skipped and the result equals an uninterrupted run; the same
    call on the complete store it made returns at once (``resumed`` = ``episodes``: nothing
    run). Raises, before the first episode: ``FileExistsError`` if ``out`` holds another
    dataset (of other settings or seeds) and ``overwrite`` is false, an ``OSError`` naming
    the path if it cannot be written,
    :class:`~umiable_bench.replay_writer.ResumeMismatchError` if ``<out>.partial`` holds a
    collection with another task, embodiment, obs mode or first seed (or more seeds than
    asked for). SIGINT or SIGTERM raise :class:`CollectionInterrupted` once the episode being
    committed, if any, is on disk.
    """
    import gymnasium as gym
    from tqdm import tqdm

    from umiable_bench import registry
    from umiable_bench.env import OBS_MODES
    from umiable_bench.replay_writer import ReplayBufferWriter, ResumeMismatchError, staging_path
    from umiable_bench import agent as agent_mod

    if not isinstance(episodes, int) or isinstance(episodes, bool) or episodes < 1:
        raise ValueError(f"episodes must be a positive int, got {episodes!r}")
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    if obs_mode not in OBS_MODES:
        raise ValueError(f"obs_mode {obs_mode!r} is not one of {OBS_MODES}")
    from umiable_bench.tasks.demonstrator import ReplayAgent
    from umiable_bench.tasks.perturb import DemoStyle

    style = DemoStyle() if style is None else style
    if not isinstance(style, DemoStyle):
        raise TypeError(f"style must be a DemoStyle, got {style!r}")
    registry.make_task(task), registry.make_embodiment(embodiment)
    # These identify the collection: a resumed one must have the same.
    identity = {"task": task, "embodiment": embodiment, "obs_mode": obs_mode, "fps": 10,
                "seed_start": seed, "rot6d": "first two columns of the rotation matrix",
                "quat": "wxyz", "demo_style": style.to_attrs()}
    finished = None if overwrite else _finished(out, identity, episodes)
    if finished is not None:  # the same call again: nothing to do
        n_ok = int(finished.get("episodes_successful", 0))
        if progress:
            print(f"already done: {out} holds this collection, complete ({n_ok} of {episodes} "
                  f"seed{'s' * (episodes != 1)} successful); nothing to run", file=sys.stderr)
        return {"task": task, "attempted": episodes, "successful": n_ok, "out": str(out),
                "strategies": list(finished.get("strategies", [])), "resumed": episodes}
    writer = env = bar = None
    try:
        with _Signals() as signals:
            with signals.hold():  # checks the output and opens (or resumes) the store
                try:
                    writer = ReplayBufferWriter(out, attrs=identity, overwrite=overwrite)
                except ResumeMismatchError as e:
                    raise _mismatch(e) from None
            # All progress is committed with each episode in one atomic write, so it agrees
            # with the episodes on disk.
            done = int(writer.attrs.get("episodes_attempted", 0))
            n_ok = writer.n_episodes
            strategies: list[str] = list(writer.attrs.get("strategies", []))
            if done > episodes:
                raise ResumeMismatchError(
                    f"{writer.partial_path} holds an interrupted collection that already attempted "
                    f"{done} seed{'s' * (done != 1)} ({seed}..{seed + done - 1}); ask for --episodes {done} or more to "
                    f"finish it, or delete {writer.partial_path} to start over")
            if done and progress:
                print(f"resuming {writer.partial_path}: {n_ok} episode{'s' * (n_ok != 1)} saved, seeds {seed}.."
                      f"{seed + done - 1} done", file=sys.stderr)
            env = gym.make(registry.env_id(task, embodiment), obs_mode=obs_mode)
            obs_keys = list(env.observation_space.spaces)
            bar = tqdm(total=episodes, initial=done, desc=f"collect {task}", disable=not progress,
                       unit="ep")
            for s in range(seed + done, seed + episodes):
                demonstrator = ReplayAgent(style=style)
                r = agent_mod.run_episode(env, demonstrator, s, record=True)
                strategy = r.extras.get("strategy", "")
                attempted = s - seed + 1
                with signals.hold():
                    if r.success:
                        if strategy not in strategies:
                            strategies.append(strategy)
                        n_ok += 1
                        writer.add_episode(
                            episode_arrays(r.frames, obs_keys,
                                           demonstrator.plan if style.perturbs else None),
                            meta={"episode_seed": s, "strategy": strategies.index(strategy)},
                            attrs={"episodes_attempted": attempted, "episodes_successful": n_ok,
                                   "strategies": strategies})
                    else:
                        writer.update_attrs({"episodes_attempted": attempted,
                                             "episodes_successful": n_ok, "strategies": strategies})
                bar.set_postfix(success=f"{n_ok}/{attempted}", refresh=False)
                bar.update(1)
            with signals.hold(last=True):
                writer.close()
    except KeyboardInterrupt as e:
        saved, path = (writer.n_episodes, writer.partial_path) if writer else (0, staging_path(out))
        raise CollectionInterrupted(getattr(e, "signum", signal.SIGINT), saved, path) from None
    finally:
        if writer is not None:
            writer.release()
        if bar is not None:
            bar.close()
        if env is not None:
            env.close()
    return {"task": task, "attempted": episodes, "successful": n_ok, "out": str(out),
            "strategies": strategies, "resumed": done}
