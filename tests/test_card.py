"""``umiable card``: a robot's UMI-ability card in one command, its tracking profile's probes,
its interval, resuming, and its refusals of bad input (one line each)."""
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from umiable_bench import agent as agent_mod
from umiable_bench import cli, registry
from umiable_bench.env import UmiEnv
from umiable_bench.leaderboard import tracking_profile as tp
from umiable_bench.metrics import umi_ability_interval

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "plugin.py"


@pytest.fixture
def gantry():
    cli.load_plugin(str(EXAMPLE))
    yield sys.modules["plugin"].SlowGantry
    registry.EMBODIMENTS.pop("SlowGantry", None)
    agent_mod.AGENTS.pop("dp_zero_noise", None)


def test_spearman_is_the_rank_correlation_with_ties():
    from scipy.stats import spearmanr

    rng = np.random.default_rng(0)
    for _ in range(20):
        x, y = rng.integers(0, 5, 9).astype(float), rng.normal(size=9)
        if np.ptp(x) == 0:
            continue
        assert tp.spearman(x, y) == pytest.approx(spearmanr(x, y).statistic, abs=1e-12)
    assert math.isnan(tp.spearman(np.zeros(5), np.arange(5.0)))


def test_the_profile_tells_a_speed_limited_robot_from_the_oracle(gantry):
    """The gantry (0.15 m/s an axis) falls behind a fast reference and its own cost ranks
    that exactly; the Oracle follows at every speed and its cost is zero, so it ranks nothing."""
    slow = tp.speed_sweep(UmiEnv("PegInHole", gantry()), seed=1000)
    err = {v: np.mean(r) for v, r in zip(slow["speeds"], slow["errors_mm"])}
    assert err[0.05] < 2 and err[0.6] > 50
    fast = tp.speed_sweep(UmiEnv("PegInHole", "Oracle"), seed=1000)
    assert max(map(max, fast["errors_mm"])) < 2
    fid = tp.cost_fidelity(UmiEnv("PegInHole", gantry()), seed=1000)
    assert len(fid["states"]) == tp.FIDELITY_STATES and fid["median_spearman"] > 0.9
    assert math.isnan(tp.cost_fidelity(UmiEnv("PegInHole", "Oracle"), seed=1000)["median_spearman"])


def test_hold_still_drift_against_a_world_fixed_target():
    """LaggyOracle (a lag and a wandering offset) drifts under "hold where you are", since every
    chunk re-anchors on where it lagged to; with the target fixed in the world it stays near."""
    from umiable_bench.embodiments import validation

    h = tp.hold_still(UmiEnv("PegInHole", validation.LaggyOracle()), seed=1000)
    assert len(h["hold"]["trace_mm"]) == 10 and h["hold"]["ended"] is None
    assert h["drift_max_mm"] > 2 * h["fixed_max_mm"]


def test_the_interval_holds_the_estimate_and_does_not_collapse():
    robot = {"a": [True] * 3 + [False] * 7, "b": [True] * 10}
    oracle = {"a": [True] * 10, "b": [True] * 9 + [False]}
    lo, hi = umi_ability_interval(robot, oracle)
    assert lo < (0.3 + 1 / 0.9) / 2 < hi
    lo, hi = umi_ability_interval({"a": [True] * 2}, {"a": [True] * 2})
    assert lo < 0.9 < 1.0 < hi  # all succeeded in 2: a wide interval, not [1, 1]
    assert umi_ability_interval({"a": [True]}, {"a": [True]}) == umi_ability_interval({"a": [True]}, {"a": [True]})
    assert all(math.isnan(v) for v in umi_ability_interval({"a": [True]}, {"b": [True]}))


@pytest.mark.slow
def test_a_card_in_one_command_and_its_rerun_repeats_nothing(tmp_path, capsys):
    """The plug-in robot's card from the command line: DP and EADP on it and on the Oracle
    under each anchor apart, CARD.md with its UMI-ability and tracking profile under each, the
    figures; the same command again runs no episode and no probe."""
    out = tmp_path / "card"
    argv = ["--plugin", str(EXAMPLE), "card", "--embodiment", "SlowGantry", "--tasks", "PegInHole",
            "--episodes", "1", "--workers", "1", "--out", str(out)]
    try:
        assert cli.main(argv) == 0
        text = (out / "CARD.md").read_text()
        kept = []
        for kind in ("measured", "commanded"):
            recs = [json.loads(x) for x in (out / kind / "episodes.jsonl").read_text().splitlines()]
            assert sorted((r["agent"], r["embodiment"]) for r in recs) == [
                ("dp", "Oracle"), ("dp", "SlowGantry"), ("eadp", "Oracle"), ("eadp", "SlowGantry")]
            assert {r["anchor"]["kind"] for r in recs} == {kind}
            for name in ("success.png", "tracking.png"):
                assert (out / kind / name).stat().st_size > 10_000 and f"({kind}/{name})" in text
            kept += [(out / kind / "episodes.jsonl").read_bytes(), (out / kind / "profile.json").read_bytes()]
        assert "# UMI-ability card: SlowGantry" in text and text.count("**UMI-ability ") == 2 and "95% interval" in text
        assert "## Anchored at the measured tcp" in text
        assert "## Anchored at the commanded path (held within 30 mm and 0.1 rad" in text
        assert "| anchor | UMI-ability [95%]" in text and "| PegInHole |" in text and "### Tracking profile" in text
        capsys.readouterr()
        assert cli.main(argv) == 0
        assert [(out / k / f).read_bytes() for k in ("measured", "commanded")
                for f in ("episodes.jsonl", "profile.json")] == kept
        assert (out / "CARD.md").read_text() == text
        one = tmp_path / "one"  # one anchor: its files in --out itself
        assert cli.main(argv[:-1] + [str(one), "--anchor", "commanded"]) == 0
        assert (one / "episodes.jsonl").is_file() and "(success.png)" in (one / "CARD.md").read_text()
    finally:
        registry.EMBODIMENTS.pop("SlowGantry", None)
        agent_mod.AGENTS.pop("dp_zero_noise", None)


def _one_line_error(capsys, argv, *needles):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    for n in needles:
        assert n in err, err


def test_bad_card_input_is_one_line(tmp_path, capsys, readonly_dir, monkeypatch):
    _one_line_error(capsys, ["card", "--embodiment", "Gantry9", "--out", str(tmp_path / "c")],
                    "'Gantry9' is not registered", "UR10e", "--plugin")
    _one_line_error(capsys, ["card", "--embodiment", "UR10e", "--out", str(readonly_dir / "c")],
                    "cannot write results to --out")
    (tmp_path / "file").write_text("x")
    _one_line_error(capsys, ["card", "--embodiment", "UR10e", "--out", str(tmp_path / "file")], "is a file")
    # another registry without the Oracle (the real one's order is kept: reports sort by it)
    monkeypatch.setattr(registry, "EMBODIMENTS", {k: v for k, v in registry.EMBODIMENTS.items() if k != "Oracle"})
    _one_line_error(capsys, ["card", "--embodiment", "UR10e", "--out", str(tmp_path / "c")], "no Oracle registered")
    monkeypatch.undo()
    broken = tmp_path / "broken_robot.py"
    broken.write_text("raise RuntimeError('my robot needs a licence key')\n")
    with pytest.raises(SystemExit, match="broken_robot failed on import: RuntimeError: my robot needs a licence key"):
        cli.main(["--plugin", str(broken), "card", "--embodiment", "UR10e", "--out", str(tmp_path / "c")])
    assert not (tmp_path / "c").exists()


def test_a_card_compares_each_anchor_with_the_published_table_of_the_same_anchor():
    from umiable_bench.leaderboard.card import published_rates

    rate = {}
    for anchor in ("measured", "commanded"):
        pub = published_rates(anchor)
        assert pub is not None, f"no published {anchor} table"
        row = pub[(pub.agent == "dp") & (pub.task == "RotateValve") & (pub.embodiment == "UAM")]
        rate[anchor] = float(row.success_rate.iloc[0])
    assert rate["commanded"] > rate["measured"]  # the anchor's effect on the UAM (13% against 90% published)
