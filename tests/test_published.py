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


@pytest.mark.skipif(not (FULL / "episodes.jsonl").is_file(), reason="no published full run")
def test_the_published_leaderboard_is_remade_from_its_records(tmp_path):
    recs = _records(FULL / "episodes.jsonl")
    assert len(recs) == 960 and all(r.get("git_commit") for r in recs)
    notes = (ROOT / "leaderboard" / "published" / "discussion.md").read_text()
    _, md = write_report(recs, tmp_path, notes=notes)
    published = (FULL / "LEADERBOARD.md").read_text()
    assert md.strip() in published  # everything after the header, byte for byte
    for name in ("leaderboard.csv", "dp_vs_eadp.csv", "claims.csv"):
        pd.testing.assert_frame_equal(pd.read_csv(tmp_path / name), pd.read_csv(FULL / name))
    # the README's table is the comparison's rows
    readme = (ROOT / "README.md").read_text()
    rows = [line for line in comparison_markdown(summarise(recs)).splitlines() if line.startswith("| ")
            and not line.startswith("| gap closed")]
    assert rows and all(line in readme for line in rows), [line for line in rows if line not in readme]


ABLATION = ROOT / "leaderboard" / "published" / "ablation-PegInHole-UAMDisturbed"


@pytest.mark.skipif(not (ABLATION / "episodes.jsonl").is_file(), reason="no published ablation")
def test_the_published_ablation_is_remade_from_its_records():
    from umiable_bench.leaderboard.ablation import ablation_markdown, ablation_table

    table = ablation_table(_records(ABLATION / "episodes.jsonl"))
    assert set(table.episodes) == {30} and len(table) == 12  # lambda 0-3 (6), exact and frozen
    assert ablation_markdown(table, "PegInHole", "UAMDisturbed") == (ABLATION / "ABLATION.md").read_text()
    pd.testing.assert_frame_equal(table.reset_index(drop=True), pd.read_csv(ABLATION / "ablation.csv"),
                                  check_dtype=False)
