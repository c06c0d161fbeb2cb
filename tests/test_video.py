"""Rollout videos: ``umiable video``, the RecordVideo wrapper, frame counts and fps read back."""
import gymnasium as gym
import pytest

from umiable_bench.cli import main
from umiable_bench.video import RecordVideo, record_episode, video_info
from conftest import hold_action

SMALL = ["--width", "96", "--height", "64"]


def test_cli_video_of_a_short_episode(tmp_path, capsys):
    out = tmp_path / "peg.mp4"
    rc = main(["video", "--task", "PegInHole", "--embodiment", "Oracle", "--seed", "0", "--out", str(out),
               "--max-steps", "2", *SMALL])
    assert rc == 0 and out.is_file()
    assert "41 frames at 25 fps" in capsys.readouterr().out
    info = video_info(out)
    # one frame at reset and 20 per 0.8 s step: 1.6 s of simulation at 25 fps, real speed
    assert info["frames"] == 41 and info["fps"] == 25.0 and info["size"] == (96, 64)
    assert info["duration"] == pytest.approx(41 / 25, abs=0.05)
    assert not [p for p in tmp_path.iterdir() if p != out]  # no temporary file left


def test_cli_video_of_a_learned_agent_in_a_new_folder(tmp_path, capsys):
    """dp and eadp as evaluate runs them (the same seed gives the episode the evaluator
    records), into a folder the command makes."""
    from umiable_bench.leaderboard.evaluate import evaluate, plan_jobs

    out = tmp_path / "videos" / "peg.mp4"
    s = record_episode("PegInHole", "Oracle", 1000, out, agent="eadp", agent_params={"guidance_scale": 1.0},
                       width=96, height=64)
    assert out.is_file()
    (rec,) = evaluate(plan_jobs([("eadp", {"guidance_scale": 1.0})], ["PegInHole"], ["Oracle"], 1, 1000),
                      tmp_path / "eval", progress=False)
    assert (s["success"], s["sim_time"]) == (rec["success"], rec["sim_time"])
    rc = main(["video", "--task", "PegInHole", "--embodiment", "Oracle", "--agent", "eadp", "--guidance-scale", "1",
               "--seed", "1000", "--out", str(tmp_path / "new" / "peg.mp4"), "--max-steps", "1", *SMALL])
    said = capsys.readouterr().out
    assert rc == 0 and (tmp_path / "new" / "peg.mp4").is_file() and "(eadp): " in said
    assert "(1 step); 21 frames at 25 fps" in said  # one step, in the singular


def test_a_whole_episode_plays_at_real_speed(tmp_path):
    s = record_episode("PegInHole", "UR10e", 1, tmp_path / "ur.mp4", fps=10, width=96, height=64)
    info = video_info(s["out"])
    assert s["success"] and info["frames"] == s["frames"] and info["fps"] == 10.0
    # a frame every 0.1 s of simulated time, and the one at reset
    assert s["frames"] == 1 + int(round(s["sim_time"] * 10))
    assert info["duration"] == pytest.approx(s["sim_time"] + 0.1, abs=0.05)


def test_cli_video_errors(tmp_path, capsys):
    assert main(["video", "--task", "PegInHole", "--embodiment", "Oracle", "--out", str(tmp_path / "x.avi")]) == 2
    assert "mp4" in capsys.readouterr().err
    (tmp_path / "file").write_text("")
    assert main(["video", "--task", "PegInHole", "--embodiment", "Oracle",
                 "--out", str(tmp_path / "file" / "x.mp4")]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err
    (tmp_path / "file").unlink()
    from umiable_bench.baselines.policy import checkpoint_path

    assert main(["video", "--task", "PegInHole", "--embodiment", "Oracle", "--agent", "dp",
                 "--checkpoint", str(checkpoint_path("PickAndPlace")), "--out", str(tmp_path / "x.mp4")]) == 2
    assert "trained for task 'PickAndPlace'" in capsys.readouterr().err
    assert main(["video", "--task", "PegInHole", "--embodiment", "Oracle", "--agent-param", "k=1",
                 "--out", str(tmp_path / "x.mp4")]) == 2
    assert "unexpected keyword argument 'k'" in capsys.readouterr().err
    assert main(["video", "--task", "PegInHole", "--embodiment", "Oracle", "--out", str(tmp_path / "x.mp4"),
                 "--width", "95", "--max-steps", "1"]) == 2
    assert "even" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())
    with pytest.raises(SystemExit):
        main(["video", "--task", "PegInHole", "--embodiment", "Oracle", "--out", "x.mp4", "--fps", "7"])


def test_record_video_keeps_every_frame(tmp_path):
    env = gym.make("umiable/PickAndPlace-Oracle-v0", render_mode="rgb_array_list", render_width=96, render_height=64)
    env = RecordVideo(env, str(tmp_path / "ours"), episode_trigger=lambda ep: True)
    env.reset(seed=0)
    for _ in range(2):
        env.step(hold_action())
    env.close()
    (f,) = (tmp_path / "ours").glob("*.mp4")
    info = video_info(f)
    assert info["frames"] == 41 and info["fps"] == 25.0


def test_gymnasium_record_video_plays_at_real_speed(tmp_path):
    env = gym.make("umiable/PickAndPlace-Oracle-v0", render_mode="rgb_array", render_width=96, render_height=64)
    env = gym.wrappers.RecordVideo(env, str(tmp_path / "gym"), episode_trigger=lambda ep: True)
    env.reset(seed=0)
    for _ in range(2):
        env.step(hold_action())
    env.close()
    (f,) = (tmp_path / "gym").glob("*.mp4")
    info = video_info(f)
    assert info["frames"] == 3 and info["fps"] == 1.25  # one picture per 0.8 s step
    assert info["duration"] == pytest.approx(3 * 0.8, abs=0.05)
