"""Summaries: success counts, the AUC rule, Markdown and rich output."""

from __future__ import annotations

import io

import pytest
from rich.console import Console

from manifests import to_table
from stages.evaluate import summarize_evaluations


def _row(sequence: str, ate: float | None, success: bool, method: str = "syncmatch", pass_: int | None = 1,
         estimated: int = 100, error: str | None = None) -> dict:
    return {
        "sequence": sequence, "method": method, "pass": pass_, "trajectory": f"/runs/{sequence}.txt",
        "num_frames": 100, "num_estimated": estimated, "ate_se3_cm": ate,
        "ate_sim3_cm": None if ate is None else ate * 0.9, "sim3_scale": None if ate is None else 1.01,
        "rpe_trans_cm": None if ate is None else 0.3, "rpe_rot_deg": None if ate is None else 0.1,
        "success": success, "error": error,
    }


@pytest.fixture
def table():
    return to_table("evaluations", [
        _row("sofa_1", 1.0, True),
        _row("table_3", 5.0, True),
        _row("large_loop", 25.0, False),
        _row("plant_2", 0.5, False, estimated=90),  # accurate but lost its tail
        _row("mannequin", None, False, estimated=0, error="no estimated poses"),
    ])


def test_counts_and_auc(table) -> None:
    summary = summarize_evaluations(table)
    assert summary.num_sequences == 5
    assert summary.evaluated == 4
    assert summary.successes == 2
    # 2 cm: 1.0 (sofa) + 0 ; 8 cm: 7 + 3 ; the incomplete (plant) and unevaluated ones add 0.
    assert summary.auc == {2.0: pytest.approx(1.0), 8.0: pytest.approx(10.0)}
    assert summarize_evaluations(table, thresholds_cm=(30.0,)).auc == {30.0: pytest.approx(29 + 25 + 5)}
    assert [r.status for r in summary.rows] == ["fail", "error", "fail", "ok", "ok"]  # sorted by sequence


def test_markdown_has_every_sequence_and_the_auc(table) -> None:
    md = summarize_evaluations(table).markdown()
    for seq in ("sofa_1", "table_3", "large_loop", "plant_2", "mannequin"):
        assert f"| {seq} |" in md
    assert "AUC@2cm" in md and "AUC@8cm" in md
    assert "| 1.00 | 10.00 |" in md
    assert "| large_loop | syncmatch (pass 1) | 100 | 100 | 25.00 | 22.50 |" in md
    assert "error: no estimated poses" in md
    assert "| syncmatch (pass 1) | 5 | 4 | 2 |" in md


def test_rich_table_renders(table) -> None:
    out = io.StringIO()
    Console(file=out, width=200).print(summarize_evaluations(table).rich_table())
    text = out.getvalue()
    assert "large_loop" in text and "AUC@8cm 10.00" in text and "2/5 succeeded" in text


def test_several_methods_are_summarised_apart(table) -> None:
    more = to_table("evaluations", table.to_pylist() + [_row("sofa_1", 3.0, True, method="orbslam3", pass_=None)])
    summary = summarize_evaluations(more)
    groups = [(t.method, t.pass_, t.num_sequences) for t in summary.totals]
    assert groups == [("orbslam3", None, 1), ("syncmatch", 1, 5)]
    assert summary.totals[0].auc[8.0] == pytest.approx(5.0)
    with pytest.raises(ValueError, match="totals"):
        _ = summary.auc
    assert "| orbslam3 | 1 | 1 | 1 |" in summary.markdown()
