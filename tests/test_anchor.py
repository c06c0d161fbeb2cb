"""The chunk's anchor: the measured tcp (the default, unchanged) or the commanded path held
within a cap; the tracking cost sees the anchored reference, with an exact gradient."""
import copy

import numpy as np
import pytest
import torch

from conftest import hold_action, line_actions
from umiable_bench import geometry as geo
from umiable_bench.anchor import Anchor, pull_back, reexpress, reexpress_t
from umiable_bench.env import UmiEnv
from umiable_bench.leaderboard.tracking_profile import hold_still


@pytest.mark.parametrize("kwargs, match", [
    ({"kind": "tcp"}, "anchor 'tcp' is not one of"), ({"kind": "commanded", "cap": 0.0}, "positive finite"),
    ({"kind": "commanded", "cap": float("nan")}, "got nan"), ({"kind": "commanded", "cap": -1}, "got -1"),
    ({"kind": "commanded", "rotation_cap": float("inf")}, "anchor rotation cap"), ({"cap": True}, "got True")])
def test_bad_anchors_are_one_clear_error(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Anchor(**kwargs)
    with pytest.raises(ValueError, match=match):
        UmiEnv("PegInHole", "Oracle", **{{"kind": "anchor", "cap": "anchor_cap",
                                           "rotation_cap": "anchor_rotation_cap"}[k]: v for k, v in kwargs.items()})


def test_the_commanded_anchor_is_held_within_its_caps():
    rng = np.random.default_rng(0)
    T_m = geo.make_pose(rng.normal(size=3), geo.random_rotation(rng))
    near = T_m @ geo.make_pose(np.array([0.005, 0, 0]), geo.so3_exp(np.array([0, 0, 0.05])))
    far = T_m @ geo.make_pose(np.array([0.0, 0.3, 0.4]), geo.so3_exp(np.array([0.6, 0, 0])))
    a = Anchor("commanded", cap=0.02, rotation_cap=0.1)
    np.testing.assert_allclose(a.pose(T_m, near), near, atol=1e-12)  # within the caps: as commanded
    capped = a.pose(T_m, far)
    dp = capped[:3, 3] - T_m[:3, 3]
    assert np.linalg.norm(dp) == pytest.approx(0.02)
    np.testing.assert_allclose(dp / 0.02, (far[:3, 3] - T_m[:3, 3]) / 0.5, atol=1e-12)  # toward the command
    assert np.linalg.norm(geo.so3_log(T_m[:3, :3].T @ capped[:3, :3])) == pytest.approx(0.1)
    np.testing.assert_allclose(Anchor("commanded", rotation_cap=None).pose(T_m, far)[:3, :3], far[:3, :3])  # not capped
    assert Anchor().pose(T_m, far) is T_m and a.pose(T_m, None) is T_m
    assert Anchor().config() == {"kind": "measured"}
    assert a.config() == {"kind": "commanded", "cap": 0.02, "rotation_cap": 0.1}


def test_the_re_expression_is_the_rigid_change_of_frame_and_its_gradient_pulls_back():
    rng = np.random.default_rng(1)
    T_d = geo.make_pose(rng.normal(0, 0.01, 3), geo.so3_exp(rng.normal(0, 0.05, 3)))
    A = line_actions(rng, 4, speed=0.3).detach().numpy()
    A[..., 9] = 0.03
    A[0, :, 3:6] *= 1.7  # a rot6d neither unit nor orthogonal: Gram-Schmidt commutes with R
    B = reexpress(A, T_d)
    np.testing.assert_allclose(geo.vec9_to_pose(B[..., :9]), T_d @ geo.vec9_to_pose(A[..., :9]), atol=1e-12)
    assert np.array_equal(B[..., 9], A[..., 9])
    At = torch.tensor(A, requires_grad=True)
    Bt = reexpress_t(At, T_d)
    np.testing.assert_allclose(Bt.detach().numpy(), B, atol=1e-14)
    W = torch.tensor(rng.normal(size=A.shape))
    (g,) = torch.autograd.grad((Bt * W).sum(), At)
    np.testing.assert_allclose(pull_back(W.numpy(), T_d)[..., :9], g.numpy()[..., :9], atol=1e-13)


def _walk(env, n=3):
    env.reset(seed=3)
    a = np.zeros((16, 10))
    a[:, 3] = a[:, 7] = 1.0
    a[:, 0] = np.linspace(0.01, 0.3, 16)  # 0.19 m/s forward: the UAM lags behind it
    infos = [env.step(a)[-1] for _ in range(n)]
    return infos


def test_the_tracking_cost_sees_the_anchored_reference_with_an_exact_gradient():
    """Under the commanded anchor (after two steps, so it sits off the measured tcp), the UAM's
    cost of an action is its cost re-expressed from the measured tcp; autograd's gradient and
    the numpy path's agree, and both are central finite differences of the cost."""
    env = UmiEnv("PegInHole", "UAM", anchor="commanded")
    info = _walk(env, 2)[-1]
    assert 1e-4 < info["anchor_offset"] <= 0.03 + 1e-12
    A = line_actions(np.random.default_rng(5), 3, speed=0.4)
    cost = env.tracking_cost(A)
    T_d = geo.pose_inv(env.embodiment.ee_pose(env.data)) @ env.anchor_pose()
    with torch.no_grad():
        direct = env.embodiment.tracking_cost(env.model, env.data, reexpress_t(A, T_d))
    torch.testing.assert_close(cost.detach(), direct, rtol=1e-12, atol=0)
    (g,) = torch.autograd.grad(cost.sum(), A)
    c2, g2 = env.tracking_cost_grad(A.detach().numpy().copy())
    np.testing.assert_allclose(c2, cost.detach().numpy(), rtol=1e-9)
    assert np.abs(g2 - g.numpy()).max() <= 1e-7 * np.abs(g.numpy()).max()
    A0 = A.detach().clone()
    for b, k, j in ((0, 3, 0), (1, 7, 1), (2, 12, 4)):
        d = torch.zeros_like(A0)
        d[b, k, j] = 1e-6
        fd = float((env.tracking_cost(A0 + d) - env.tracking_cost(A0 - d))[b] / 2e-6)
        assert float(g[b, k, j]) == pytest.approx(fd, rel=1e-4, abs=1e-7)


def test_the_measured_anchor_is_the_env_as_it_was():
    env = UmiEnv("PegInHole", "UAM")
    infos = _walk(env)
    assert all("anchor_offset" not in i for i in infos)
    assert env.anchor_pose() is not None and np.array_equal(env.anchor_pose(), env.embodiment.ee_pose(env.data))


def test_holding_still_under_the_commanded_anchor_does_not_drift():
    """LaggyOracle (a lag and a wandering offset) drifts under "hold where you are" when each
    chunk re-anchors on its lag; anchored on the commanded path it holds its start pose about
    as well as it holds a world-fixed target. The cap holds at every step."""
    from umiable_bench.embodiments.validation import LaggyOracle

    measured = hold_still(UmiEnv("PegInHole", LaggyOracle()), seed=1000)
    commanded = hold_still(UmiEnv("PegInHole", LaggyOracle(), anchor="commanded"), seed=1000)
    assert commanded["drift_max_mm"] < 0.5 * measured["drift_max_mm"]
    assert commanded["drift_max_mm"] < 2 * measured["fixed_max_mm"] + 1.0
    env = UmiEnv("PegInHole", LaggyOracle(), anchor="commanded", anchor_cap=0.005)
    env.reset(seed=1000)
    a = hold_action(float(env.gripper.width(env.data)))
    a[:, 1] = np.linspace(0.03, 0.5, 16)  # far faster than the lag follows
    offsets = [env.step(a)[-1]["anchor_offset"] for _ in range(4)]
    assert max(offsets) == pytest.approx(0.005) and min(offsets[1:]) > 0.004


def test_a_copy_under_the_commanded_anchor_steps_as_the_original():
    env = UmiEnv("PegInHole", "UAM", anchor="commanded")
    _walk(env, 2)
    twin = copy.deepcopy(env)
    assert twin.anchor == env.anchor
    np.testing.assert_array_equal(twin.anchor_pose(), env.anchor_pose())
    a = hold_action(0.0)
    o1, *_, i1 = env.step(a)
    o2, *_, i2 = twin.step(a)
    assert i1["anchor_offset"] == i2["anchor_offset"] and i1["tracking_error"] == i2["tracking_error"]


def test_the_anchor_is_in_every_record_and_the_hash_and_another_anchor_is_refused(tmp_path, capsys):
    """``--anchor commanded``: the records say so and carry another configuration hash (the
    measured anchor's is the one made before anchors); the same --out under the measured anchor
    is refused in one line, as another version is; a bad cap is one line before anything runs."""
    import json

    from umiable_bench import cli, provenance, registry

    base = ["evaluate", "--task", "PegInHole", "--embodiment", "Oracle", "--agent", "replay", "--episodes", "1",
            "--workers", "1", "--out", str(tmp_path)]
    assert cli.main(base + ["--anchor", "commanded", "--anchor-cap", "0.01"]) == 0  # the rotation cap's default
    (rec,) = [json.loads(x) for x in (tmp_path / "episodes.jsonl").read_text().splitlines()]
    assert rec["anchor"] == {"kind": "commanded", "cap": 0.01, "rotation_cap": 0.1} and rec["success"]
    plain = provenance.config_hash(registry.make_task("PegInHole"), registry.make_embodiment("Oracle"))
    assert rec["config_hash"] != plain
    capsys.readouterr()
    assert cli.main(base + ["--seed", "1001"]) == 2
    err = capsys.readouterr().err.strip()
    assert "deployed under another anchor" in err and len(err.splitlines()) == 1
    for bad, say in ((["--anchor-cap", "nan"], "anchor cap must be a positive finite number, got nan"),
                     (["--anchor-cap", "-0.02"], "got -0.02"), (["--anchor-rotation-cap", "0"], "rotation cap")):
        assert cli.main(base[:-1] + [str(tmp_path / "other"), "--anchor", "commanded", *bad]) == 2
        err = capsys.readouterr().err.strip()
        assert say in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "other").exists()
    with pytest.raises(SystemExit):
        cli.main(base + ["--anchor", "tcp"])
    assert "invalid choice: 'tcp'" in capsys.readouterr().err


def test_the_replay_agent_is_unaffected_by_the_anchor():
    """The scripted demonstration's targets are in the world, expressed from the pose the env
    anchors an action at: under either anchor the same waypoints in the world, so the same
    episode (only each chunk's first 0.1 s, from the anchor to the first waypoint, differs)."""
    from umiable_bench.agent import make_agent, run_episode

    out = []
    for anchor in ("measured", "commanded"):
        env = UmiEnv("PegInHole", "Oracle", anchor=anchor)
        r = run_episode(env, make_agent("replay"), 1000)
        out.append((r.success, r.steps, r.tracking_error_mean))
    assert out[0][:2] == out[1][:2] and out[0][0]
    assert out[1][2] == pytest.approx(out[0][2], rel=0.05)
