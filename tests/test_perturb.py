"""Demonstrations that hold recoveries (the ``dart`` style): the offset's size and shape, the
labels that lead back to the plan, via-points, the style in the store, and its refusals."""
import math
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

from umiable_bench import collect as collect_mod
from umiable_bench import geometry as geo
from umiable_bench.replay_buffer import load_replay_buffer
from umiable_bench.replay_writer import ResumeMismatchError
from umiable_bench.tasks.demonstrator import ReplayAgent, make_plan
from umiable_bench.tasks.perturb import DemoStyle, PerturbedPlan, add_via_points, style_rng

TASK = "PegInHole"


def _pose(pq):
    pq = np.asarray(pq, np.float64)
    return geo.pq_to_pose(pq[..., :3], pq[..., 3:])


@pytest.fixture(scope="module")
def env():
    e = gym.make(f"umiable/{TASK}-Oracle-v0")
    yield e
    e.close()


def _plan(env, seed):
    env.reset(seed=seed)
    return make_plan(env.unwrapped, np.random.default_rng([seed, 7919]))


def test_bad_style_parameters_are_clear_errors():
    for kw, name in (({"pos": -0.01}, "pos"), ({"pos": 0.5}, "pos"), ({"rot": math.nan}, "rot"),
                     ({"fade": math.inf}, "fade"), ({"contact_level": 1.5}, "contact_level"),
                     ({"via": "far"}, "via"), ({"freq": (0.8, 0.2)}, "freq"), ({"freq": (0.0, 1.0)}, "freq"),
                     ({"freq": 3}, "freq"), ({"ramp_in": True}, "ramp_in")):
        with pytest.raises(ValueError, match=f"{name}=.*expected"):
            DemoStyle(**kw)
    with pytest.raises(ValueError, match="'wobbly' is not one of"):
        DemoStyle("wobbly")
    assert DemoStyle.from_attrs(None).name == "clean"  # a store from before styles
    s = DemoStyle(pos=0.01)
    assert DemoStyle.from_attrs(s.to_attrs()) == s and DemoStyle("clean").to_attrs() == {"name": "clean"}


def test_the_offset_is_smooth_about_a_centimetre_and_fades_at_contact(env):
    style = DemoStyle()
    free, near, speeds = [], [], []
    for seed in range(12):
        plan = _plan(env, seed)
        pp = PerturbedPlan(plan, style, style_rng(seed))
        assert pp.envelope(0.0) == 0.0 and np.array_equal(pp.offset(0.0), np.zeros(6))
        t = np.arange(0.0, plan.duration + 2.0, 0.02)
        o = np.array([pp.offset(x) for x in t])
        env_ = np.array([pp.envelope(x) for x in t])
        assert ((0 <= env_) & (env_ <= 1)).all()
        free += list(np.linalg.norm(o[env_ > 0.99, :3], axis=1))
        for seg in plan.segments:
            if seg.contact:
                inside = (t >= seg.t0) & (t <= seg.t0 + seg.duration) & (t > style.ramp_in)
                np.testing.assert_allclose(env_[inside], style.contact_level, atol=1e-12)
                near += list(np.linalg.norm(o[inside, :3], axis=1))
        speeds.append(np.abs(np.diff(o[:, :3], axis=0)).max() / 0.02)
    free, near = np.array(free), np.array(near)
    # per-axis scale 15 mm: a median free-space offset near a centimetre, 95% under about 2.5 cm
    assert 0.006 < np.median(free) < 0.02 and np.percentile(free, 95) < 0.035
    # in contact: the envelope's level times the sinusoids' bound (per axis sqrt(3), so 3 in norm)
    assert np.max(near) <= style.contact_level * style.pos * 3 + 1e-12
    assert np.median(near) < 0.3 * np.median(free)
    # it changes over about a second: at most 2 pi f_max |a| per axis (0.8 Hz, |a| <= 1.7 * 15 mm)
    assert max(speeds) < 2 * np.pi * 0.8 * 1.8 * style.pos


def test_via_points_bow_free_moves_only_and_keep_their_ends(env):
    plan = _plan(env, 3)
    before = [(s.T0.copy(), s.T1.copy(), s.t0, s.duration, s.path) for s in plan.segments]
    add_via_points(plan, np.random.default_rng(0), 0.02)
    bowed = 0
    for s, (T0, T1, t0, dur, path) in zip(plan.segments, before):
        assert (s.t0, s.duration) == (t0, dur)
        if s.path is path:
            continue
        bowed += 1
        assert not s.contact and np.linalg.norm(T1[:3, 3] - T0[:3, 3]) >= 0.05
        np.testing.assert_allclose(s.path(0.0), T0, atol=1e-12)
        np.testing.assert_allclose(s.path(1.0), T1, atol=1e-12)
        mid = s.path(0.5)[:3, 3] - 0.5 * (T0[:3, 3] + T1[:3, 3])
        assert np.linalg.norm(mid) <= 0.02 + 1e-9 and mid[2] >= -1e-12
    assert bowed >= 1


def test_a_dart_demonstration_is_the_clean_plan_s_strategy_and_timing(env):
    for seed in (0, 1):
        clean, dart = ReplayAgent(), ReplayAgent(style=DemoStyle())
        env.reset(seed=seed)
        clean.reset(env, seed), dart.reset(env, seed)
        T_clean = clean.plan.sample(1.0)[0]
        assert clean.plan.strategy == dart.plan.strategy
        assert [(s.t0, s.duration, s.contact) for s in clean.plan.segments] == \
               [(s.t0, s.duration, s.contact) for s in dart.plan.segments]
        # and a clean plan is what it was before styles: the planner's own draws only
        np.testing.assert_array_equal(T_clean, _plan(env, seed).sample(1.0)[0])


def test_dart_frames_are_labelled_with_the_way_back_to_the_plan(tmp_path, env):
    out = tmp_path / "d.zarr"
    style = DemoStyle()
    s = collect_mod.collect(TASK, 3, out, progress=False, style=style)
    buf = load_replay_buffer(out)
    assert buf.attrs["demo_style"] == style.to_attrs() and s["successful"] == buf.n_episodes >= 2
    offs = []
    for e in range(buf.n_episodes):
        ep = buf.episode(e)
        seed = int(buf.meta["episode_seed"][e])
        agent = ReplayAgent(style=style)
        env.reset(seed=seed)
        agent.reset(env, seed)
        n = ep["time"].shape[0]
        for i in range(n):
            t = float(ep["time"][i, 0])
            T_plan, _ = agent.plan.sample(t)
            T_cmd, _ = agent.executed.sample(t)
            np.testing.assert_allclose(_pose(ep["action_pose_world"][i]), T_plan, atol=2e-6)
            np.testing.assert_allclose(_pose(ep["command_pose_world"][i]), T_cmd, atol=2e-6)
            # the label: the next 16 planned waypoints from where the hand measurably is
            T_meas = _pose(ep["ee_pose_world"][i])
            want = geo.pose_inv(T_meas)[None] @ np.stack(  # past the end: the last frame again
                [agent.plan.sample(float(ep["time"][min(i + 1 + k, n - 1), 0]))[0] for k in range(16)])
            got = collect_mod.relative_action(ep, i)
            np.testing.assert_allclose(got[:, :3], want[:, :3, 3], atol=2e-5)
            offs.append(np.linalg.norm(T_meas[:3, 3] - T_plan[:3, 3]))
    assert max(offs) > 0.005  # the hand was off the plan, and the labels say the way back


def test_a_collection_of_another_style_is_not_resumed_into(tmp_path, monkeypatch):
    from umiable_bench.replay_writer import ReplayBufferWriter

    out = tmp_path / "p.zarr"
    real = ReplayBufferWriter.add_episode

    def stop_after_one(self, *a, **kw):
        real(self, *a, **kw)
        raise KeyboardInterrupt

    monkeypatch.setattr(ReplayBufferWriter, "add_episode", stop_after_one)
    with pytest.raises(collect_mod.CollectionInterrupted):
        collect_mod.collect(TASK, 3, out, progress=False, style=DemoStyle("clean"))
    monkeypatch.setattr(ReplayBufferWriter, "add_episode", real)
    with pytest.raises(ResumeMismatchError, match="--style"):
        collect_mod.collect(TASK, 3, out, progress=False, style=DemoStyle())


@pytest.mark.slow
def test_cli_style_flags_and_train_refuses_another_style(tmp_path):
    out = tmp_path / "c.zarr"
    cmd = [sys.executable, "-m", "umiable_bench.cli", "collect", "--task", TASK, "--episodes", "1"]
    r = subprocess.run(cmd + ["--out", str(out), "--style-param", "pos=0.9"], capture_output=True, text=True)
    assert r.returncode == 2 and "pos=0.9" in r.stderr and "[0.0, 0.05]" in r.stderr
    r = subprocess.run(cmd + ["--out", str(out), "--style-param", "size=1"], capture_output=True, text=True)
    assert r.returncode == 2 and "'size=1'" in r.stderr and "NAME one of" in r.stderr
    r = subprocess.run(cmd + ["--out", str(out), "--style", "clean", "--style-param", "pos=0.01"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "applies to --style dart" in r.stderr
    r = subprocess.run(cmd + ["--out", str(out), "--style", "clean"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert load_replay_buffer(out).attrs["demo_style"] == {"name": "clean"}
    r = subprocess.run([sys.executable, "-m", "umiable_bench.cli", "train", "--task", TASK, "--data", str(out),
                        "--out", str(tmp_path / "run"), "--steps", "2", "--demo-style", "dart"],
                       capture_output=True, text=True)
    assert r.returncode == 1 and "'clean' demonstrations, not the 'dart'" in r.stderr
    assert not (tmp_path / "run").exists()
