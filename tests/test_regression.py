"""CI regression of success rates against the committed reference (leaderboard/regression.py)."""
import json

import pytest

from umiable_bench.leaderboard import regression


def test_the_tolerance_is_binomial_plus_one_episode():
    assert regression.tolerance(4, 4) == pytest.approx(1.0)  # p = 1: only the one flipped episode
    assert regression.tolerance(2, 4) == pytest.approx(1.6448536 * 1.0 + 1.0)
    ref = {"dp|PegInHole|Oracle": {"episodes": 4, "successes": 4, "errors": 0},
           "dp|PegInHole|UAMDisturbed": {"episodes": 4, "successes": 2, "errors": 0}}
    same = json.loads(json.dumps(ref))
    assert regression.compare(ref, same) == []
    one_less = {**same, "dp|PegInHole|Oracle": {"episodes": 4, "successes": 3, "errors": 0}}
    assert regression.compare(ref, one_less) == []
    two_less = {**same, "dp|PegInHole|Oracle": {"episodes": 4, "successes": 2, "errors": 0}}
    assert regression.compare(ref, two_less) == ["dp|PegInHole|Oracle: 2/4 successes, the reference 4/4 "
                                                 "(tolerance 1.00)"]
    assert "not evaluated" in regression.compare(ref, {})[0]
    errs = {**same, "dp|PegInHole|Oracle": {"episodes": 4, "successes": 4, "errors": 1}}
    assert "error rows" in regression.compare(ref, errs)[0]
    recs = [{"agent": "eadp", "agent_params": {"guidance_scale": 1.5}, "task": "PegInHole", "embodiment": "Oracle",
             "success": s} for s in (True, False, None)]
    assert regression.counts(recs) == {"eadp(guidance_scale=1.5)|PegInHole|Oracle":
                                       {"episodes": 2, "successes": 1, "errors": 1}}


def test_the_reference_was_made_by_its_command_for_this_subset():
    ref = regression.load_reference()
    assert ref["command"] == "python -m umiable_bench.leaderboard.regression --write"
    assert (ref["episodes"], ref["seed"], ref["lambda"]) == (regression.EPISODES, regression.SEED, regression.LAMBDA)
    keys = {f"{a}|{t}|{e}" for a in ("dp", "eadp(guidance_scale=1.5)") for t in regression.TASKS
            for e in regression.EMBODIMENTS}
    assert set(ref["counts"]) == keys
    assert all(c["episodes"] == regression.EPISODES and c["errors"] == 0 for c in ref["counts"].values())


def test_success_rates_have_not_regressed(tmp_path):
    """The subset, evaluated now with 2 workers: every group within its binomial tolerance."""
    bad = regression.check(tmp_path, workers=2)
    assert not bad, "success rates fell below the committed reference:\n" + "\n".join(bad)
