"""The leaderboard's report on synthetic records: the DP / EADP, DP / refine and DP / ranked comparisons,
UMI-ability and the gap closed, the paper's findings with their noise, any subset of agents, and
the lambda ablation's table and figure (no episode is run here)."""
import pytest

from umiable_bench.leaderboard.report import write_report


def _synthetic(rates):
    """Records with the given successes: {(agent, params, task, embodiment): (k, n)}."""
    out = []
    for (agent, params, task, emb), (k, n) in rates.items():
        for s in range(n):
            r = {"agent": agent, "task": task, "embodiment": emb, "seed": s, "success": s < k,
                 "tracking_error_mean": 0.001, "tracking_error_max": 0.002}
            if params:
                r["agent_params"] = dict(params)
            out.append(r)
    return out


def test_dp_against_eadp_umi_ability_gap_closed_and_the_papers_numbers(tmp_path):
    from umiable_bench.leaderboard.report import PAPER_SR, comparison, summarise

    lam = (("guidance_scale", 1.5),)
    recs = _synthetic({("dp", None, "PegInHole", "Oracle"): (10, 10), ("eadp", lam, "PegInHole", "Oracle"): (10, 10),
                       ("dp", None, "PickAndPlace", "Oracle"): (8, 10), ("eadp", lam, "PickAndPlace", "Oracle"): (8, 10),
                       ("dp", None, "PegInHole", "UAMDisturbed"): (2, 10),
                       ("eadp", lam, "PegInHole", "UAMDisturbed"): (6, 10),
                       ("dp", None, "PickAndPlace", "UAMDisturbed"): (4, 10),
                       ("eadp", lam, "PickAndPlace", "UAMDisturbed"): (4, 10)})
    recs.append({**recs[-1], "seed": 99, "success": None, "error": "boom"})  # an error row counts nowhere
    c = comparison(summarise(recs)).set_index("embodiment")
    u = c.loc["UAMDisturbed"]
    assert u.tasks == 2 and u.sr_dp == pytest.approx(0.3) and u.sr_eadp == pytest.approx(0.5)
    assert u.umi_ability_dp == pytest.approx((0.2 / 1.0 + 0.4 / 0.8) / 2)
    assert u.umi_ability_eadp == pytest.approx((0.6 / 1.0 + 0.4 / 0.8) / 2)
    assert u.gap_closed == pytest.approx((0.5 - 0.3) / (0.9 - 0.3))
    p = [PAPER_SR[t]["UAMDisturbed"] for t in ("PegInHole", "PickAndPlace")]
    assert u.paper_sr_dp == pytest.approx((p[0][0] + p[1][0]) / 200)
    assert c.loc["Oracle"].umi_ability_dp == pytest.approx(1.0) and pd_isnan(c.loc["Oracle"].gap_closed)
    _, md, _ = write_report(recs, tmp_path)
    assert "| PegInHole | 100/100 (100/100) | 20/60 (30/66) |" in md
    assert "| gap closed by EADP | - (-) | 0.33 (" in md
    assert "1 error row)" in md
    assert (tmp_path / "dp_vs_eadp.png").stat().st_size > 10_000 and (tmp_path / "dp_vs_eadp.csv").is_file()
    assert not (tmp_path / "dp_vs_eadp_refine.csv").exists() and "DP / refine" not in md


def test_the_release_refinement_is_compared_with_dp_beside_eadp(tmp_path):
    import pandas as pd

    from umiable_bench.leaderboard.report import comparison, summarise

    lam = (("guidance_scale", 1.5),)
    rates = {("dp", None, "PegInHole", "Oracle"): (10, 10), ("dp", None, "PegInHole", "UAM"): (2, 10)}
    rates.update({(a, lam, "PegInHole", e): k for a, (e, k) in
                  [("eadp", ("Oracle", (10, 10))), ("eadp", ("UAM", (3, 10))),
                   ("eadp_refine", ("Oracle", (9, 10))), ("eadp_refine", ("UAM", (6, 10)))]})
    _, md, _ = write_report(_synthetic(rates), tmp_path)
    assert "### DP / EADP success % (dp / eadp(guidance_scale=1.5);" in md
    assert "### DP / refine success % (dp / eadp_refine(guidance_scale=1.5);" in md
    assert "| gap closed by refine | - (-) | 0.50 (" in md
    assert "| PegInHole | 100/90 (100/100) | 20/60 (" in md
    refined = pd.read_csv(tmp_path / "dp_vs_eadp_refine.csv").set_index("embodiment")
    assert refined.loc["UAM"].gap_closed == pytest.approx((0.6 - 0.2) / (1.0 - 0.2))
    assert comparison(summarise(_synthetic(rates))).set_index("embodiment").loc["UAM"].sr_eadp == pytest.approx(0.3)
    assert "DP / ranked" not in md and not (tmp_path / "dp_vs_dp_ranked.csv").exists()
    # the cost-ranked sampler, its own table beside them
    k8 = (("samples", 8),)
    rates.update({("dp_ranked", k8, "PegInHole", "Oracle"): (10, 10), ("dp_ranked", k8, "PegInHole", "UAM"): (4, 10)})
    _, md, _ = write_report(_synthetic(rates), tmp_path)
    assert "### DP / ranked success % (dp / dp_ranked(samples=8);" in md and "| gap closed by ranked | - (-) | 0.25 (" in md
    ranked = pd.read_csv(tmp_path / "dp_vs_dp_ranked.csv").set_index("embodiment")
    assert ranked.loc["UAM"].sr_eadp == pytest.approx(0.4)


def pd_isnan(x):
    import math

    return isinstance(x, float) and math.isnan(x)


def test_the_papers_findings_are_checked_with_their_noise():
    from umiable_bench.leaderboard.report import claims, claims_markdown, summarise

    lam = (("guidance_scale", 1.5),)
    rates = {"Oracle": ((30, 30), (30, 30)), "UR10e": ((27, 30), (29, 30)), "UAM": ((28, 30), (28, 30)),
             "UAMDisturbed": ((6, 30), (24, 30))}
    recs = _synthetic({k: v for e, (d, a) in rates.items()
                       for k, v in ((("dp", None, "PegInHole", e), d), (("eadp", lam, "PegInHole", e), a))})
    c = claims(summarise(recs)).set_index("claim")
    assert list(c.index) == ["DP: Oracle >= UR10e", "DP: UR10e >= UAM", "DP: UAM > UAMDisturbed",
                             "EADP >= DP on UAM", "EADP >= DP on UAMDisturbed", "EADP's gain is largest on UAMDisturbed"]
    assert not c.loc["DP: UR10e >= UAM"].holds  # 27 < 28 of 30 ...
    assert not c.loc["DP: UR10e >= UAM"].beyond_noise  # ... within noise
    assert c.loc["DP: UAM > UAMDisturbed"].holds and c.loc["DP: UAM > UAMDisturbed"].beyond_noise  # 28 against 6
    assert c.loc["DP: UAM > UAMDisturbed"].paper_holds  # the paper's PegInHole: 100 against 30
    g = c.loc["EADP's gain is largest on UAMDisturbed"]
    assert g.holds and g.ours == pytest.approx((18 / 30, 2 / 30)) and g.beyond_noise
    assert c.loc["EADP >= DP on UAM"].holds and not c.loc["EADP >= DP on UAM"].beyond_noise  # equal
    md = claims_markdown(summarise(recs))
    assert "| DP: UR10e >= UAM | UR10e / UAM | 90 / 93 | 100 / 100 | **no** | no (-3 points) |" in md


@pytest.mark.parametrize("agents", [("eadp",), ("dp",), ("replay",), ("eadp", "eadp2"), ("dp", "replay")])
def test_a_report_of_any_subset_of_agents_is_written_and_says_what_needs_dp(tmp_path, agents):
    """EADP without DP (or DP alone, or two EADPs) still gets every agent's table; the DP / EADP
    comparison, the findings and Fig. 5, which need both, say so instead of crashing."""
    from umiable_bench.leaderboard.report import claims, comparison

    names = {"eadp": ("eadp", (("guidance_scale", 1.5),)), "eadp2": ("eadp", (("guidance_scale", 2.0),)),
             "dp": ("dp", None), "replay": ("replay", None)}
    recs = _synthetic({(*names[a], "PegInHole", e): (3, 4) for a in agents for e in ("Oracle", "UAM")})
    summary, md, _ = write_report(recs, tmp_path)
    assert len(summary) == 2 * len(agents) and (tmp_path / "leaderboard.csv").is_file()
    assert "The DP / EADP comparison and the paper's findings need " in md
    need = {("eadp",): "dp", ("dp",): "eadp", ("replay",): "dp and eadp", ("eadp", "eadp2"): "dp and exactly one eadp "
            "agent", ("dp", "replay"): "eadp"}[agents]
    assert f"need {need} beside the agents run here" in md
    assert "### eadp(guidance_scale=1.5)" in md if "eadp" in agents else "### dp" in md or "### replay" in md
    assert not (tmp_path / "dp_vs_eadp.png").exists() and not (tmp_path / "claims.csv").exists()
    assert comparison(summary, "dp", "eadp(guidance_scale=1.5)").empty
    assert claims(summary, "dp", "eadp(guidance_scale=1.5)").empty


def test_the_lambda_ablation_table_and_figure(tmp_path):
    from umiable_bench.leaderboard.ablation import ablation_figure, ablation_jobs, ablation_markdown, ablation_table

    jobs = ablation_jobs("PegInHole", "UAMDisturbed", [0.0, 1.5], ["exact", "frozen"], episodes=3, seed=1000)
    assert len(jobs) == 12 and {j.agent for j in jobs} == {"eadp"}
    assert {j.params for j in jobs} == {'{"gradient":"exact","guidance_scale":0.0}',
                                        '{"gradient":"exact","guidance_scale":1.5}',
                                        '{"gradient":"frozen","guidance_scale":0.0}',
                                        '{"gradient":"frozen","guidance_scale":1.5}'}
    with pytest.raises(ValueError, match="at least one guidance scale"):
        ablation_jobs("PegInHole", "UAM", [], ["exact"], 1, 0)
    recs = []
    for lam, g, wins in ((0.0, "exact", 1), (1.5, "exact", 3), (0.0, "frozen", 1), (1.5, "frozen", 2)):
        recs += [{"agent": "eadp", "agent_params": {"guidance_scale": lam, "gradient": g}, "task": "PegInHole",
                  "embodiment": "UAMDisturbed", "seed": s, "success": s < wins} for s in range(3)]
    recs.append({**recs[0], "seed": 7, "success": None, "error": "died"})
    t = ablation_table(recs)
    row = t[(t.gradient == "exact") & (t.guidance_scale == 0.0)].iloc[0]
    assert (row.episodes, row.successes, row.errors) == (3, 1, 1)
    md = ablation_markdown(t, "PegInHole", "UAMDisturbed")
    assert "| 1.5 | 100 [44-100] (n=3) | 67 [21-94] (n=3) |" in md and "1 error row)" in md
    ablation_figure(t, tmp_path / "a.png", "PegInHole", "UAMDisturbed")
    assert (tmp_path / "a.png").stat().st_size > 10_000


def test_one_umi_ability_per_agent_and_robot_in_every_table(tmp_path):
    """UMI-ability is one number for an agent on a robot: its success there over its own on the
    Oracle, the same in the agent's own table and in the DP / EADP comparison (once the EADP
    table divided by EADP's Oracle rate and the comparison by DP's); its header names the
    denominator."""
    from umiable_bench.leaderboard.report import UMI_ABILITY_ROW, comparison, summarise, umi_ability_table

    lam = (("guidance_scale", 1.5),)
    recs = _synthetic({("dp", None, "PegInHole", "Oracle"): (8, 10), ("eadp", lam, "PegInHole", "Oracle"): (10, 10),
                       ("dp", None, "PegInHole", "UAM"): (4, 10), ("eadp", lam, "PegInHole", "UAM"): (6, 10)})
    summary, md, _ = write_report(recs, tmp_path)
    u = comparison(summary).set_index("embodiment").loc["UAM"]
    assert u.umi_ability_dp == pytest.approx(0.5) and u.umi_ability_eadp == pytest.approx(0.6)
    assert umi_ability_table(summary, "eadp(guidance_scale=1.5)")["UAM"] == pytest.approx(u.umi_ability_eadp)
    assert umi_ability_table(summary, "dp")["UAM"] == pytest.approx(u.umi_ability_dp)
    assert f"| {UMI_ABILITY_ROW} | 1.00 | 0.60 |" in md and f"| {UMI_ABILITY_ROW} | 1.00 | 0.50 |" in md
    assert "| UMI-ability DP / EADP (each over its own Oracle rate) | 1.00 / 1.00 | 0.50 / 0.60 |" in md
    assert u.gap_closed == pytest.approx((0.6 - 0.4) / (0.8 - 0.4))  # the gap is DP's


def test_a_gap_within_noise_closes_no_share():
    """A gap closed computed from a gap within noise says so instead of a figure: DP 9 of 10,
    the Oracle 10 of 10 and EADP 8 of 10 once printed -1.00."""
    from umiable_bench.leaderboard.report import comparison, comparison_markdown, summarise

    lam = (("guidance_scale", 1.5),)
    recs = _synthetic({("dp", None, "PegInHole", "Oracle"): (10, 10), ("eadp", lam, "PegInHole", "Oracle"): (10, 10),
                       ("dp", None, "PegInHole", "UR10e"): (9, 10), ("eadp", lam, "PegInHole", "UR10e"): (8, 10),
                       ("dp", None, "PegInHole", "UAM"): (2, 10), ("eadp", lam, "PegInHole", "UAM"): (5, 10)})
    summary = summarise(recs)
    c = comparison(summary).set_index("embodiment")
    assert pd_isnan(c.loc["UR10e"].gap_closed) and not c.loc["UR10e"].gap_beyond_noise
    assert c.loc["UAM"].gap_beyond_noise and c.loc["UAM"].gap_closed == pytest.approx(3 / 8)
    assert not c.loc["Oracle"].gap_beyond_noise and pd_isnan(c.loc["Oracle"].gap_closed)
    line = next(x for x in comparison_markdown(summary).splitlines() if x.startswith("| gap closed"))
    assert line.startswith("| gap closed by EADP | - (-) | gap within noise (-) | 0.3")
    assert "-1.00" not in line


def test_without_the_oracle_no_empty_file_is_written_and_the_report_says_why(tmp_path):
    """DP and EADP on robots without the Oracle: every agent's table, a line that UMI-ability
    and the comparison need the Oracle's episodes, and only the files that hold something,
    each of them listed (header-only CSVs and an unlisted figure once were written)."""
    from umiable_bench.leaderboard.report import NEEDS_ORACLE

    lam = (("guidance_scale", 1.5),)
    recs = _synthetic({(a, p, "PegInHole", e): (3, 4) for a, p in (("dp", None), ("eadp", lam))
                       for e in ("UR10e", "UAMDisturbed")})
    _, md, files = write_report(recs, tmp_path)
    assert NEEDS_ORACLE in md and "add Oracle to --embodiment" in md and "UMI-ability (" not in md
    assert sorted(p.name for p in files) == ["LEADERBOARD.md", "leaderboard.csv", "success_rates.png"]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in files)


def test_the_failures_table_names_the_cause_first_and_the_stages_never_reached():
    from umiable_bench.leaderboard.report import failures_markdown

    base = {"task": "OpenAndRetrieve", "embodiment": "UAM", "agent": "dp"}
    recs = [{**base, "seed": 1, "success": True, "failure": "", "dropped_at": None, "stages": {"door_open": 5.0}},
            {**base, "seed": 2, "success": False, "failure": "dropped the can at 9.0 s; then UAM hit the floor",
             "dropped_at": 9.0, "stages": {"door_open": 6.0}},
            {**base, "seed": 3, "success": False, "failure": "UAM left the arena", "dropped_at": None,
             "stages": {"door_open": None}},
            {**base, "seed": 4, "success": False, "failure": "", "dropped_at": None, "stages": {"door_open": None}},
            {**base, "task": "PegInHole", "seed": 5, "success": False, "failure": "", "dropped_at": None},
            {**base, "seed": 6, "success": None, "error": "crashed"}]
    md = failures_markdown(recs)
    assert "| OpenAndRetrieve | UAM | dp | 3 | 1 | 1 | 1 | 2 |" in md
    assert "| PegInHole | UAM | dp | 1 | 0 | 0 | 1 | - |" in md
    assert md.index("OpenAndRetrieve | UAM") < md.index("PegInHole | UAM")  # registry order
    assert "| not reached: door open |" in md
    assert failures_markdown([recs[0]]) == ""
