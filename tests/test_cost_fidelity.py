"""The tracking cost per knot (``UmiEnv.tracking_cost_knots``: what ``benchmarks/cost_fidelity.py``
holds against the executed tcp) adds up to the cost, under either anchor, and the benchmark's
tiny run gives its figures."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from umiable_bench.env import UmiEnv
from conftest import SATURATING, line_actions, step_action

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("embodiment", ["UR10e", "UAM", "UAMDisturbed", "Oracle"])
@pytest.mark.parametrize("anchor", ["measured", "commanded"])
def test_the_cost_per_knot_adds_up_to_the_cost(embodiment, anchor):
    env = UmiEnv("PegInHole", embodiment, anchor=anchor)
    env.reset(seed=4)
    env.step(step_action(0.3 * SATURATING[0][0], 0.3 * SATURATING[0][1], SATURATING[0][2], 0.08))
    A = np.concatenate([line_actions(np.random.default_rng(5), 3, 0.3).detach().numpy(),
                        np.stack([step_action(*s, 0.08) for s in SATURATING[1:3]])])
    knots = env.tracking_cost_knots(A)
    cost, _ = env.tracking_cost_grad(A)
    assert knots.shape == (5, 16) and np.all(knots >= 0)
    np.testing.assert_allclose(knots.sum(axis=1), cost, rtol=1e-12, atol=1e-15)
    w = env.embodiment.knot_weights
    assert w.shape == (6,) and np.all(w >= 0)
    if embodiment != "Oracle":
        assert np.all(cost > 0) and w.min() > 0
        # a knot's term weighs that waypoint's error: a far step's first waypoint, 0.1 s away,
        # costs more than a slow line's
        assert knots[3:, 0].min() > knots[:3, 0].max()


def test_the_cost_per_knot_checks_its_input():
    env = UmiEnv("PegInHole", "UAM")
    env.reset(seed=0)
    with pytest.raises(TypeError, match="float64"):
        env.tracking_cost_knots(np.zeros((1, 16, 10), np.float32))
    bad = step_action(0.0, 0.0, 0, 0.08)[None].copy()
    bad[0, 3, 0] = 2.0
    with pytest.raises(ValueError, match="outside the action space"):
        env.tracking_cost_knots(bad)


def test_the_benchmark_s_tiny_run_gives_its_figures(tmp_path):
    out = tmp_path / "fidelity.json"
    r = subprocess.run([sys.executable, "benchmarks/cost_fidelity.py", "--embodiments", "UAM", "--tasks", "PegInHole",
                        "--anchors", "measured", "--episodes", "1", "--every", "1", "--states", "2", "--samples", "3",
                        "--json", str(out)], capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(out.read_text())
    states = res["states"]
    assert len(states) == 2 and all(s["phase"] in ("free", "contact", "carrying") for s in states)
    for s in states:
        assert len(s["predicted"]) == len(s["realized"]) == len(s["error"]) == 6  # 3 DP + 3 EADP
        assert all(np.isfinite(s[k]).all() and min(s[k]) >= 0 for k in ("predicted", "realized", "error"))
        assert max(s["error"]) < 0.2  # metres: an executed step stays near its reference
    cell = next(c for c in res["cells"] if c["phase"] == "all")
    assert cell["states"] == 2 and -1 <= cell["spearman_cost"] <= 1 and cell["realized_over_predicted"] > 0
    assert "UAM" in r.stdout and "rho(c)" in r.stdout


def test_the_closed_loop_predictor_s_tiny_run(tmp_path):
    """The 50 Hz controller run on the UAM's model as the predictor: its figures are finite, and
    it predicts the executed step's cost to within an order of magnitude."""
    out = tmp_path / "closed.json"
    r = subprocess.run([sys.executable, "benchmarks/cost_fidelity.py", "--embodiments", "UAM", "--tasks", "PegInHole",
                        "--anchors", "measured", "--episodes", "1", "--every", "2", "--states", "1", "--samples", "2",
                        "--predictor", "closed-loop", "--json", str(out)], capture_output=True, text=True, cwd=ROOT,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    (state,) = json.loads(out.read_text())["states"]
    p, real = np.array(state["predicted"]), np.array(state["realized"])
    assert np.all(p > 0) and np.all(np.isfinite(p))
    assert 0.1 < np.median(real / p) < 10


def test_the_model_error_diagnostic_s_tiny_run(tmp_path):
    """``--model-error``: the UAM's model replayed under the executed commands and run in closed
    loop, against the executed tcp; the closed loop stays within centimetres of it."""
    out = tmp_path / "model.json"
    r = subprocess.run([sys.executable, "benchmarks/cost_fidelity.py", "--embodiments", "UAM", "--tasks", "PegInHole",
                        "--anchors", "measured", "--episodes", "1", "--every", "2", "--states", "1", "--samples", "2",
                        "--model-error", "--json", str(out)], capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    (state,) = json.loads(out.read_text())["states"]
    model = state["model"]
    keys = {"open_loop", "closed_loop", "to_reference", "attitude", "joints"}
    assert set(model) == keys | {"hold_" + k for k in keys}
    assert all(len(v) == 3 and np.all(np.isfinite(v)) and min(v) >= 0 for v in model.values())
    assert max(model["closed_loop"]) < 0.05 and "airframe attitude" in r.stdout


@pytest.mark.parametrize("argv,message", [
    (["--samples", "0"], "--samples must be at least 1, got 0"),
    (["--scale", "-1"], "--scale must be a finite number >= 0, got -1.0"),
    (["--predictor", "closed-loop", "--embodiments", "UR10e"], "--predictor closed-loop is for the UAMs only"),
    (["--cost-config", "horizn=8"], "'horizn' is not an MPCConfig field"),
])
def test_the_benchmark_refuses_a_bad_setting(argv, message):
    r = subprocess.run([sys.executable, "benchmarks/cost_fidelity.py", *argv], capture_output=True,
                       text=True, cwd=ROOT, timeout=300)
    assert r.returncode != 0 and message in r.stderr, r.stderr[-2000:]


def test_the_privileged_pick_executes_the_best_tracked_sample():
    """``benchmarks/trackability_bound.py``'s bound ranks candidates by the tcp error each
    realizes in one step from a copy of the env (the env itself untouched), the lowest wins."""
    import copy

    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        from trackability_bound import _privileged_agent
    finally:
        sys.path.pop(0)
    env = UmiEnv("PegInHole", "UAM")
    env.reset(seed=4)
    cand = np.stack([step_action(*s, 0.08) for s in SATURATING[:3]]).astype(np.float32)
    t0 = env.data.time
    errs = [copy.deepcopy(env).step(a)[-1]["tracking_error"] for a in cand]
    got = _privileged_agent(3).scores(env, cand)
    np.testing.assert_array_equal(got, errs)
    assert env.data.time == t0 and len(set(errs)) == 3


def test_the_trackability_bound_s_tiny_run_and_its_checks(capsys):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        from trackability_bound import main
    finally:
        sys.path.pop(0)
    assert main(["--embodiment", "Oracle", "--episodes", "1", "--samples", "2", "--max-steps", "1"]) == 0
    out = capsys.readouterr().out
    assert "privileged" in out and "share of the privileged pick's gain" in out
    with pytest.raises(SystemExit) as e:
        main(["--samples", "1"])
    assert e.value.code == 2
    assert "--samples must be at least 2 (a choice among samples), got 1" in capsys.readouterr().err
