"""The scripted demonstrator: success over a seeded sample, human speeds, several strategies."""
from collections import Counter

import gymnasium as gym
import numpy as np
import pytest

from umiable_bench.tasks.demonstrator import FREE_SPEED, Plan, min_jerk, make_plan, run_demo

TASKS = ["OpenAndRetrieve", "PegInHole", "RotateValve", "PickAndPlace"]
N_SEEDS = 25  # the closing note reports the full 100 per task


@pytest.mark.slow
@pytest.mark.parametrize("task", TASKS)
def test_demonstrator_success_rate(task):
    env = gym.make(f"umiable/{task}-Oracle-v0")
    results = [run_demo(env, 1000 + s, record=False) for s in range(N_SEEDS)]
    ok = sum(r.success for r in results)
    assert ok >= int(np.ceil(0.96 * N_SEEDS)), f"{task}: {ok}/{N_SEEDS}"
    strategies = Counter(r.strategy for r in results)
    assert len(strategies) >= 2, strategies


@pytest.mark.parametrize("task", ["PegInHole", "PickAndPlace"])
def test_the_perturbed_demonstrator_still_succeeds(task):
    """The dart style's offset fades at contact, so the demonstrator keeps its success (148/150
    PegInHole, 100/100 elsewhere when the style's parameters were set); the two tasks with the
    tightest contacts, on seeds apart from those."""
    from umiable_bench.agent import run_episode
    from umiable_bench.tasks.demonstrator import ReplayAgent
    from umiable_bench.tasks.perturb import DemoStyle

    env = gym.make(f"umiable/{task}-Oracle-v0")
    ok = sum(run_episode(env, ReplayAgent(style=DemoStyle()), 1000 + s).success for s in range(N_SEEDS))
    assert ok >= int(np.ceil(0.96 * N_SEEDS)), f"{task}: {ok}/{N_SEEDS}"


@pytest.mark.parametrize("task", TASKS)
def test_demonstrations_move_at_human_speeds(task):
    env = gym.make(f"umiable/{task}-Oracle-v0")
    u = env.unwrapped
    peaks = []
    for s in range(5):
        env.reset(seed=s)
        plan = make_plan(u, np.random.default_rng([s, 7919]))
        t = np.arange(0, plan.duration, 0.01)
        p = np.array([plan.sample(x)[0][:3, 3] for x in t])
        v = np.linalg.norm(np.diff(p, axis=0), axis=1) / 0.01
        peaks.append(v.max())
    assert max(peaks) <= FREE_SPEED[1] * 1.05
    assert max(peaks) >= FREE_SPEED[0]


def test_min_jerk_profile():
    tau = np.linspace(0, 1, 1001)
    s = min_jerk(tau)
    assert s[0] == 0 and s[-1] == 1 and np.all(np.diff(s) >= 0)
    v = np.gradient(s, tau)
    assert v[0] == pytest.approx(0, abs=1e-2) and v[-1] == pytest.approx(0, abs=1e-2)
    assert v.max() == pytest.approx(1.875, rel=1e-3)


def test_plan_is_smooth_and_jitter_is_small():
    rng = np.random.default_rng(0)
    T0 = np.eye(4)
    plan = Plan(T0, 0.08, rng)
    plan.move(np.array([0.3, 0.0, 0.0]), speed=0.5).pause((0.5, 0.5))
    T_end, _ = plan.sample(plan.duration + 1.0)
    assert np.linalg.norm(T_end[:3, 3] - [0.3, 0, 0]) < 0.004
    plain = Plan(T0, 0.08, np.random.default_rng(0), jitter_pos=0.0, jitter_rot=0.0)
    plain.move(np.array([0.3, 0.0, 0.0]), speed=0.5)
    T, _ = plain.sample(plain.duration / 2)
    assert T[0, 3] == pytest.approx(0.15)


def test_same_seed_same_demonstration():
    env = gym.make("umiable/PegInHole-Oracle-v0")
    a = run_demo(env, 5)
    b = run_demo(env, 5)
    assert a.strategy == b.strategy and len(a.frames) == len(b.frames)
    np.testing.assert_array_equal(a.frames[-1]["ee_pos"], b.frames[-1]["ee_pos"])


def _corners(nominal, half):
    return [nominal + np.array([sx, sy]) * half for sx in (-1, 1) for sy in (-1, 1)]


def _corner_scenes(task):
    """Scenes at the corners of the task's randomisation (the release's ranges at least)."""
    if task == "PickAndPlace":
        from umiable_bench.tasks import pick_and_place as pnp

        t = pnp.PickAndPlace
        r = np.array([t.randomisation, t.randomisation])
        return [(c, b) for c in _corners(t.can_nominal, r) for b in _corners(t.bowl_nominal, r)
                if np.linalg.norm(c - b) >= pnp.MIN_SEPARATION]
    from umiable_bench.tasks import peg_in_hole as pih

    t = pih.PegInHole
    return _corners(t.hole_nominal, t.hole_range)


@pytest.mark.parametrize("task", ["PickAndPlace", "PegInHole"])
def test_demonstrator_succeeds_at_the_corners_of_the_randomisation(task, monkeypatch):
    from umiable_bench.tasks import peg_in_hole as pih
    from umiable_bench.tasks import pick_and_place as pnp

    env = gym.make(f"umiable/{task}-Oracle-v0")
    failed, n = [], 0
    for i, scene in enumerate(_corner_scenes(task)):
        if task == "PickAndPlace":
            monkeypatch.setattr(pnp.PickAndPlace, "draw_positions",
                                lambda self, rng, s=scene: (s[0].copy(), s[1].copy()))
        else:
            monkeypatch.setattr(pih.PegInHole, "draw_hole_position", lambda self, rng, s=scene: s.copy())
        for seed in (2000 + 2 * i, 2001 + 2 * i):  # two plans (strategies, timings) per corner
            r = run_demo(env, seed, record=False)
            n += 1
            if not r.success:
                failed.append((np.round(scene, 3).tolist(), seed, r.strategy))
    assert n >= 8
    assert len(failed) <= 1, f"{task}: {len(failed)}/{n} corner demonstrations failed: {failed}"
