"""Record scripted demonstrations on the Oracle as a zarr replay buffer (DP / UMI layout).

One frame per 10 Hz tick, from t = 0 (after the reset's settle) to the end of the episode.
``data/`` keys:
  ee_pos, ee_rot6d, gripper_width, keypoints   the env's observation of that frame
                                               (pose relative to the episode start,
                                               keypoints in the tcp frame)
  ee_pose_world    (7)  measured tcp pose in the world: position + quaternion (wxyz)
  action_pose_world (7) the demonstrator's commanded tcp pose at that tick, same layout
  action_gripper_width (1)  the commanded width
  time             (1)  seconds since the episode start
  wrist_rgb        (H, W, 3) uint8, only with ``obs_mode="rgb"``
``meta/``: episode_ends, episode_seed, strategy (index into ``attrs["strategies"]``).
Only successful demonstrations are stored; the attrs say how many were attempted.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from umiable_bench import geometry as geo


def _pq(T: np.ndarray) -> np.ndarray:
    p, q = geo.pose_to_pq(T)
    return np.concatenate([p, q]).astype(np.float32)


def episode_arrays(frames: list[dict], obs_keys: list[str]) -> dict[str, np.ndarray]:
    out = {k: np.stack([f[k] for f in frames]) for k in obs_keys}
    out["ee_pose_world"] = np.stack([_pq(f["ee_pose_world"]) for f in frames])
    out["action_pose_world"] = np.stack([_pq(f["ref_pose_world"]) for f in frames])
    out["action_gripper_width"] = np.array([[f["ref_width"]] for f in frames], dtype=np.float32)
    out["time"] = np.array([[f["time"]] for f in frames], dtype=np.float32)
    return out


def collect(task: str, episodes: int, out: str | Path, *, seed: int = 0, obs_mode: str = "state",
            embodiment: str = "Oracle", progress: bool = True) -> dict:
    """Run ``episodes`` demonstrations (seeds ``seed..seed+episodes-1``) and write the
    successful ones to ``out`` atomically. Returns a summary dict."""
    import gymnasium as gym
    from tqdm import tqdm

    from umiable_bench import registry
    from umiable_bench.replay_buffer import ReplayBufferWriter
    from umiable_bench.tasks.demonstrator import run_demo

    if not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be a positive int, got {episodes!r}")
    registry.make_task(task), registry.make_embodiment(embodiment)
    env = gym.make(registry.env_id(task, embodiment), obs_mode=obs_mode)
    obs_keys = list(env.observation_space.spaces)
    strategies: list[str] = []
    n_ok = 0
    attrs = {"task": task, "embodiment": embodiment, "obs_mode": obs_mode, "fps": 10,
             "seed_start": seed, "episodes_attempted": episodes,
             "rot6d": "first two columns of the rotation matrix", "quat": "wxyz"}
    with ReplayBufferWriter(out, attrs=attrs) as writer:
        bar = tqdm(range(seed, seed + episodes), desc=f"collect {task}", disable=not progress, unit="ep")
        for s in bar:
            r = run_demo(env, s, record=True)
            if not r.success:
                continue
            if r.strategy not in strategies:
                strategies.append(r.strategy)
            writer.add_episode(episode_arrays(r.frames, obs_keys),
                               meta={"episode_seed": s, "strategy": strategies.index(r.strategy)})
            n_ok += 1
            bar.set_postfix(success=f"{n_ok}/{s - seed + 1}")
        writer.update_attrs({"strategies": strategies, "episodes_successful": n_ok})
    env.close()
    return {"task": task, "attempted": episodes, "successful": n_ok, "out": str(out),
            "strategies": strategies}
