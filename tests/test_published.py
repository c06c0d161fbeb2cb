"""The committed results are what their records say: the published LEADERBOARD.md, CSVs and the
README's table are remade from the committed episodes (no number typed in by hand)."""
import json
from pathlib import Path

import pandas as pd
import pytest

from umiable_bench.leaderboard.report import comparison_markdown, summarise, write_report

ROOT = Path(__file__).resolve().parents[1]
FULL = ROOT / "leaderboard" / "published" / "full"


def _records(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def test_the_published_leaderboard_is_remade_from_its_records(tmp_path):
    recs = _records(FULL / "episodes.jsonl")
    assert len(recs) == 1920 and all(r.get("git_commit") for r in recs)  # 16 pairs x 4 agents x 30
    notes = (ROOT / "leaderboard" / "published" / "discussion.md").read_text()
    _, md, _ = write_report(recs, tmp_path, notes=notes)
    published = (FULL / "LEADERBOARD.md").read_text()
    assert md.strip() in published  # everything after the header, byte for byte
    for name in ("leaderboard.csv", "dp_vs_eadp.csv", "claims.csv"):
        pd.testing.assert_frame_equal(pd.read_csv(tmp_path / name), pd.read_csv(FULL / name))
    for name in ("dp_vs_eadp_refine.csv", "dp_vs_dp_ranked.csv"):
        pd.testing.assert_frame_equal(pd.read_csv(tmp_path / name), pd.read_csv(FULL / name))
    # the README's two tables are the DP / EADP comparisons' rows, under the measured anchor, then the commanded
    readme = (ROOT / "README.md").read_text()
    at = 0
    for folder in (FULL, FULL.with_name("full-commanded")):
        rows = [line for line in comparison_markdown(summarise(_records(folder / "episodes.jsonl"))).splitlines()
                if line.startswith("| ") and not line.startswith("| gap closed")]
        assert rows and all(line in readme for line in rows), [line for line in rows if line not in readme]
        assert readme.index(rows[1], at) >= at  # in that order
        at = readme.index(rows[1], at)


ABLATION = ROOT / "leaderboard" / "published" / "ablation-PegInHole-UAMDisturbed"


@pytest.mark.parametrize("anchor", ["measured", "commanded"])
def test_the_published_ablation_is_remade_from_its_records(anchor):
    """The lambda ablation under each anchor (the measured one's folder has no suffix)."""
    from umiable_bench.leaderboard.ablation import ablation_markdown, ablation_table

    folder = ABLATION if anchor == "measured" else ABLATION.with_name(f"{ABLATION.name}-{anchor}")
    recs = _records(folder / "episodes.jsonl")
    assert {(r.get("anchor") or {"kind": "measured"})["kind"] for r in recs} == {anchor}
    table = ablation_table(recs)
    assert set(table.episodes) == {30} and len(table) == 12  # lambda 0-3 (6), exact and frozen
    from umiable_bench.anchor import anchor_words

    words = anchor_words(recs[0]["anchor"]) if anchor != "measured" else None
    assert ablation_markdown(table, "PegInHole", "UAMDisturbed", words) == (folder / "ABLATION.md").read_text()
    pd.testing.assert_frame_equal(table.reset_index(drop=True), pd.read_csv(folder / "ablation.csv"),
                                  check_dtype=False)


REFINE0 = ROOT / "leaderboard" / "published" / "refine-lambda0"


def test_the_published_refinement_control_is_remade_from_its_records(tmp_path):
    """The release's refinement at lambda 0 (the projection alone) on both UAMs, the seeds of the
    full run: its report is remade from its records, and it is the control it says it is."""
    recs = _records(REFINE0 / "episodes.jsonl")
    assert len(recs) == 4 * 2 * 30 and all(r.get("git_commit") for r in recs)
    assert {(r["agent"], r["agent_params"]["guidance_scale"]) for r in recs} == {("eadp_refine", 0.0)}
    assert {r["embodiment"] for r in recs} == {"UAM", "UAMDisturbed"} and {r["seed"] for r in recs} == set(range(1000, 1030))
    _, md, _ = write_report(recs, tmp_path)
    assert md.strip() in (REFINE0 / "LEADERBOARD.md").read_text()
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "leaderboard.csv"), pd.read_csv(REFINE0 / "leaderboard.csv"))


COMMANDED = ROOT / "leaderboard" / "published" / "full-commanded"


def test_the_published_commanded_table_and_the_anchor_comparison_are_remade_from_their_records(tmp_path):
    """The full table under the commanded anchor (the same pairs, agents, seeds and checkpoints
    as the measured one): its report is remade from its records, every record says its anchor,
    and ANCHORS.md, the two anchors side by side, is remade from the two tables' records."""
    from umiable_bench.anchor import anchor_words
    from umiable_bench.leaderboard.report import anchors_markdown

    assert (COMMANDED / "episodes.jsonl").is_file(), "the published commanded table is missing"
    recs = _records(COMMANDED / "episodes.jsonl")
    assert len(recs) == 1920 and {r["seed"] for r in recs} == set(range(1000, 1030))
    anchors = {json.dumps(r["anchor"], sort_keys=True) for r in recs}
    assert len(anchors) == 1 and json.loads(anchors.pop())["kind"] == "commanded"
    _, md, _ = write_report(recs, tmp_path)
    assert md.strip() in (COMMANDED / "LEADERBOARD.md").read_text()
    for name in ("leaderboard.csv", "dp_vs_eadp.csv", "claims.csv", "dp_vs_eadp_refine.csv", "dp_vs_dp_ranked.csv"):
        pd.testing.assert_frame_equal(pd.read_csv(tmp_path / name), pd.read_csv(COMMANDED / name))
    table = anchors_markdown({anchor_words({"kind": "measured"}): summarise(_records(FULL / "episodes.jsonl")),
                              anchor_words(recs[0]["anchor"]): summarise(recs)})
    assert table and table.strip() in (ROOT / "leaderboard" / "published" / "ANCHORS.md").read_text()
