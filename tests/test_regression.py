"""CI regression of success rates against the committed reference (leaderboard/regression.py)."""
import json

import numpy as np
import pytest

from umiable_bench import agent as agent_mod
from umiable_bench.baselines.policy import DPAgent
from umiable_bench.leaderboard import regression


class CoarseDP(DPAgent):
    """DP sampled with one DDIM step instead of its 16 (the network's clean-sample guess from
    pure noise, as a broken sampler would give): the deliberately worse agent the regression
    must catch. Measured on the Oracle's PegInHole, seeds 1000-1019: 0 of 20, against DP's
    19 (DP acting one step late fails as clearly, but its failures run to the time limit at
    16 network calls a step: 124 s on 2 workers here, against 25 s)."""

    name = "dp_coarse"
    multi_env = False

    def _policy(self, task):
        import dataclasses

        p = super()._policy(task)
        if p.dp.config.num_inference_steps != 1:
            p.dp.config = dataclasses.replace(p.dp.config, num_inference_steps=1)
        return p


def test_the_drop_distribution_threshold_and_power_are_what_they_say():
    rng = np.random.default_rng(0)
    k, n, f = 12, 24, 0.1
    dist = regression.drop_distribution(k, n, f)
    assert sum(dist.values()) == pytest.approx(1.0) and min(dist) == -(n - k) and max(dist) == k
    draws = rng.binomial(k, f, 200_000) - rng.binomial(n - k, f, 200_000)
    for d in (0, 2, 4):
        assert np.mean(draws >= d) == pytest.approx(sum(p for x, p in dist.items() if x >= d), abs=3e-3)
    alpha = 1e-3
    d = regression.threshold(k, n, f, alpha)
    tail = lambda d: sum(p for x, p in dist.items() if x >= d)  # noqa: E731
    assert tail(d) <= alpha < tail(d - 1)  # the smallest such drop
    assert regression.threshold(10, 10, 0.0, alpha) == 1  # no flips: any loss fails
    # power: a policy 30 points worse, by simulation
    worse = rng.binomial(n, k / n - 0.3, 200_000)
    assert np.mean(k - worse >= d) == pytest.approx(regression.power(k, n, d), abs=3e-3)
    assert regression.power(5, 20, 1) == 0.0  # 25% cannot fall 30 points


def test_compare_names_each_failing_group():
    ref = {"dp|PegInHole|Oracle": {"episodes": 20, "successes": 20, "errors": 0},
           "dp|PickAndPlace|UAM": {"episodes": 24, "successes": 12, "errors": 0}}
    rule = regression.rules(ref)
    d_oracle, d_uam = rule["dp|PegInHole|Oracle"]["threshold"], rule["dp|PickAndPlace|UAM"]["threshold"]
    assert d_oracle < d_uam  # a UAM episode flips more easily on another CPU
    same = json.loads(json.dumps(ref))
    assert regression.compare(ref, same) == []
    within = {**same, "dp|PegInHole|Oracle": {"episodes": 20, "successes": 20 - d_oracle + 1, "errors": 0}}
    assert regression.compare(ref, within) == []
    past = {**same, "dp|PickAndPlace|UAM": {"episodes": 24, "successes": 12 - d_uam, "errors": 0}}
    assert regression.compare(ref, past) == [f"dp|PickAndPlace|UAM: {12 - d_uam}/24 successes, the reference 12/24 "
                                             f"(fails at {d_uam} or more fewer)"]
    assert "not evaluated" in regression.compare(ref, {})[0]
    errs = {**same, "dp|PegInHole|Oracle": {"episodes": 20, "successes": 20, "errors": 1}}
    assert "error rows" in regression.compare(ref, errs)[0]
    recs = [{"agent": "eadp", "agent_params": {"guidance_scale": 1.5}, "task": "PegInHole", "embodiment": "Oracle",
             "success": s} for s in (True, False, None)]
    assert regression.counts(recs) == {"eadp(guidance_scale=1.5)|PegInHole|Oracle":
                                       {"episodes": 2, "successes": 1, "errors": 1}}


def test_the_reference_was_made_by_its_command_for_this_subset_from_a_clean_commit():
    ref = regression.load_reference()
    assert ref["command"] == regression.COMMAND
    assert (ref["seed"], ref["lambda"]) == (regression.SEED, regression.LAMBDA)
    assert ref["pairs"] == [[p.task, p.embodiment, p.episodes, p.labels()] for p in regression.PAIRS]
    assert ref["code_version"]["git_dirty"] is False and len(ref["code_version"]["git_commit"]) == 40
    keys = {f"{a}|{p.task}|{p.embodiment}": p.episodes for p in regression.PAIRS for a in p.labels()}
    assert {k: c["episodes"] for k, c in ref["counts"].items()} == keys
    assert all(c["errors"] == 0 for c in ref["counts"].values())


def test_every_group_would_catch_a_30_point_drop_with_80_percent_probability():
    """Recomputed from the committed counts: a reference whose rates leave a group without
    the power (too few episodes, or a rate below 30%) fails here and must be resized."""
    rule = regression.rules(regression.load_reference()["counts"])
    weak = {k: round(r["power"], 3) for k, r in rule.items() if r["power"] < regression.MIN_POWER}
    assert not weak, f"groups that would miss a 30-point drop more than 20% of the time: {weak}"


def test_writing_a_reference_from_a_dirty_tree_is_refused(monkeypatch, capsys):
    import umiable_bench.provenance as prov

    before = regression.REFERENCE.read_bytes()
    monkeypatch.setattr(prov, "code_version", lambda: {"package_version": "0", "git_commit": "abc", "git_dirty": True})
    monkeypatch.setattr(regression, "evaluate_subset", lambda *a, **k: pytest.fail("evaluated"))
    assert regression.main(["--write"]) == 2
    assert "tracked files differ from commit abc" in capsys.readouterr().err
    assert regression.REFERENCE.read_bytes() == before


@pytest.mark.slow
def test_a_worse_agent_fails_the_check(tmp_path):
    """DP with a one-step sampler, on the Oracle's PegInHole group (its seeds, its episode
    count), scored as if it were DP: the check reports that group, with a margin of more than
    one flipped episode past its threshold."""
    ref = regression.load_reference()["counts"]
    key = "dp|PegInHole|Oracle"
    pair = next(p for p in regression.PAIRS if (p.task, p.embodiment) == ("PegInHole", "Oracle"))
    agent_mod.register_agent("dp_coarse", "test_regression:CoarseDP")
    try:
        from umiable_bench.leaderboard.evaluate import evaluate, plan_jobs

        jobs = plan_jobs(["dp_coarse"], [pair.task], [pair.embodiment], pair.episodes, regression.SEED)
        recs = evaluate(jobs, tmp_path, workers=2, progress=False)
    finally:
        agent_mod.AGENTS.pop("dp_coarse")
    now = regression.counts([{**r, "agent": "dp"} for r in recs])
    assert now[key]["episodes"] == pair.episodes
    bad = regression.compare({key: ref[key]}, now)
    assert len(bad) == 1 and bad[0].startswith(f"{key}: {now[key]['successes']}/{pair.episodes} successes"), bad
    d = regression.rules({key: ref[key]})[key]["threshold"]
    assert ref[key]["successes"] - now[key]["successes"] >= d + 2, (now[key], d)


@pytest.mark.slow
def test_success_rates_have_not_regressed(tmp_path):
    """The subset, evaluated now with 2 workers: every group within its threshold.

    On the machine that wrote the reference the counts come back exactly (an episode is a
    function of its seed there). On another CPU rounding differs and some episodes end the
    other way (measured: 4 of 160 leaderboard episodes, 3 of them on UAMDisturbed; 7-8% of
    UAM episodes under a 1e-6 change of the actions). The threshold of each group is the drop
    that such flips, at a per-embodiment rate bounded above those measurements (0.10 on the
    UAMs, 0.05 on the UR10e, 0.02 on the Oracle), reach with probability at most 1% over the
    whole subset (regression.threshold); a real loss of 30 points is caught with probability
    >= 80% in every group (test_every_group_would_catch_a_30_point_drop_...)."""
    bad = regression.check(tmp_path, workers=2)
    assert not bad, "success rates fell below the committed reference:\n" + "\n".join(bad)
