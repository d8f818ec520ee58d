"""`syncpose report`: one self-contained page with every sequence, its verdict and its pictures; a run
without ground truth shows every ground-truth-free part and no error plot; bad input gets clear errors."""

from __future__ import annotations

import re
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from manifests import read_manifest, to_table
from pipeline.layout import RunLayout
from stages.report import frame_signals
from tests.pipeline.helpers import cli

from .run_factory import LABEL, build_run, pair_rows


class TableReader(HTMLParser):
    """Rows of the sequence table (cell texts), the img sources and every external reference."""

    def __init__(self) -> None:
        super().__init__()
        self.rows: list[list[str]] = []
        self.headers: list[str] = []
        self.images: list[str] = []
        self.external: list[str] = []
        self._in_table = self._in_head = False
        self._cell: list[str] | None = None

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = dict(attrs)
        if tag == "table" and "sequences" in (a.get("class") or ""):
            self._in_table = True
        elif self._in_table and tag == "thead":
            self._in_head = True
        elif self._in_table and tag == "tr" and not self._in_head:
            self.rows.append([])
        elif self._in_table and tag in ("td", "th"):
            self._cell = []
        if tag == "img":
            self.images.append(a.get("src") or "")
        for key in ("src", "href"):
            value = a.get(key) or ""
            if re.match(r"^(https?:)?//", value):
                self.external.append(value)
        if tag in ("script", "link") and (a.get("src") or a.get("href")):
            self.external.append(a.get("src") or a.get("href") or "")

    def handle_endtag(self, tag: str) -> None:
        if tag == "table":
            self._in_table = False
        elif tag == "thead":
            self._in_head = False
        elif tag in ("td", "th") and self._cell is not None:
            text = "".join(self._cell).strip()
            if self._in_head:
                self.headers.append(text)
            elif self.rows:
                self.rows[-1].append(text)
            self._cell = None

    def handle_data(self, data: str) -> None:
        if self._cell is not None:
            self._cell.append(data)


def read_page_text(text: str) -> TableReader:
    reader = TableReader()
    reader.feed(text)
    return reader


def read_page(path: Path) -> TableReader:
    return read_page_text(path.read_text(encoding="utf-8"))


@pytest.fixture(scope="module")
def gt_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[str]]:
    run, names = build_run(tmp_path_factory.mktemp("report_gt"))
    code, out = cli("report", "--run-dir", run)
    assert code == 0, out
    return run, names


def test_page_lists_every_sequence_with_its_verdict_and_errors(gt_run: tuple[Path, list[str]]) -> None:
    run, names = gt_run
    page = run / "report.html"
    reader = read_page(page)
    table = {row[0]: dict(zip(reader.headers, row)) for row in reader.rows}
    assert sorted(table) == names
    assert [table[n]["verdict"] for n in names] == ["looks ok", "likely failed", "looks ok"]
    assert "depth agreement 0.50" in table[names[1]]["reason"]
    assert table[names[0]]["interpolated"] == "2" and table[names[0]]["registered"] == "10"
    evaluations = {r["sequence"]: r for r in read_manifest(run / "reports" / f"{LABEL}.parquet", "evaluations").to_pylist()}
    for name in names:  # the ATE the table shows is the evaluation's
        assert float(table[name]["ATE (cm)"]) == pytest.approx(evaluations[name]["ate_se3_cm"], abs=0.006)
        assert table[name]["result"].startswith("success")
    # self-contained: every picture inline, nothing fetched
    assert reader.images and all(src.startswith("data:image/") for src in reader.images)
    assert reader.external == []
    text = page.read_text(encoding="utf-8")
    for name in names:
        assert f'id="seq-{name}"' in text
    assert text.count("<figcaption>Against the ground truth") == len(names)
    assert text.count('class="thumb"') >= 3 * len(names)
    assert page.stat().st_size < 3_000_000
    assert "evaluation rootsift-pass0 (Markdown)" in text  # links the existing report


def test_rerun_of_report_skips_every_sequence(gt_run: tuple[Path, list[str]]) -> None:
    run, _ = gt_run
    before = (run / "report.html").read_bytes()
    code, out = cli("report", "--run-dir", run)
    assert code == 0 and "report: 0 written, 3 skipped, 0 failed" in out, out
    assert (run / "report.html").read_bytes() == before  # same inputs, same page


def test_out_writes_elsewhere_and_links_stay_relative(gt_run: tuple[Path, list[str]], tmp_path: Path) -> None:
    run, names = gt_run
    out = tmp_path / "pages" / "run.html"
    code, text = cli("report", "--run-dir", run, "--out", out)
    assert code == 0, text
    page = out.read_text(encoding="utf-8")
    href = re.search(r'href="([^"]+\.md)"', page).group(1)
    assert (out.parent / href).resolve() == (run / "reports" / f"{LABEL}.md").resolve()
    code, text = cli("report", "--run-dir", run, "--out", tmp_path)
    assert code == 2 and "--out is a folder" in text
    code, text = cli("report", "--run-dir", run)  # the default page's parts were left alone
    assert code == 0 and "report: 0 written, 3 skipped" in text, text


def test_frame_signals_see_a_pair_that_disagrees_with_the_poses() -> None:
    n = 8
    mats = np.repeat(np.eye(4)[None], n, axis=0)
    mats[:, 0, 3] = np.arange(n) * 0.1
    rows = pair_rows("s", mats, window=2)
    exact = frame_signals(np.arange(n), mats, to_table("pairs", rows))
    assert exact.pair_count.tolist() == [2, 3, 4, 4, 4, 4, 3, 2]
    assert np.nanmax(exact.residual_m) < 1e-9
    bad = [dict(r) for r in rows]
    for r in bad:  # every pair touching frame 5 is off by 5 cm
        if 5 in (r["i"], r["j"]):
            m = np.asarray(r["cam_i_from_cam_j"]).reshape(4, 4)
            m[1, 3] += 0.05
            r["cam_i_from_cam_j"] = m.reshape(-1).tolist()
    off = frame_signals(np.arange(n), mats, to_table("pairs", bad))
    assert off.residual_m[5] == pytest.approx(0.05, abs=1e-9)
    assert off.residual_m[0] < 1e-9 and off.residual_m[5] == off.residual_m.max()
    none = frame_signals(np.arange(n), mats, None)
    assert none.pair_count.sum() == 0 and np.isnan(none.residual_m).all()


def test_run_without_ground_truth_shows_every_gt_free_part(tmp_path: Path) -> None:
    run, names = build_run(tmp_path, count=2, ground_truth=False)
    code, out = cli("report", "--run-dir", run)
    assert code == 0, out
    page = (run / "report.html").read_text(encoding="utf-8")
    reader = read_page(run / "report.html")
    assert sorted(r[0] for r in reader.rows) == names
    assert "ATE (cm)" not in reader.headers and "result" not in reader.headers
    assert "this run has no ground truth" in page and "successes (ground truth)" not in page.lower()
    assert "Against the ground truth" not in page  # no empty error plot
    assert page.count("<figcaption>Trajectory (estimate, no ground truth used)") == len(names)
    assert page.count("<figcaption>Ground-truth-free signals") == len(names)
    assert page.count('class="strip"') == len(names)


def test_bad_input_gets_clear_errors(tmp_path: Path) -> None:
    run, names = build_run(tmp_path / "a", count=2, all_interpolated="scene_01", evaluate=False)
    code, out = cli("report", "--run-dir", run)
    poses = RunLayout(run).poses(LABEL, "scene_01")
    assert code == 0, out  # a fact about the estimate, not a failure of the report
    assert str(poses) in out and "is interpolated" in out
    page = (run / "report.html").read_text(encoding="utf-8")
    assert 'id="seq-scene_00"' in page and str(poses) in page and "is interpolated" in page
    verdicts = {row[0]: row[1] for row in read_page(run / "report.html").rows}
    assert verdicts == {"scene_00": "looks ok", "scene_01": "likely failed"}
    code, out = cli("export", "--run-dir", run, "--format", "mesh", "-s", "scene_01")
    assert code == 1 and "scene_01" in out and "interpolated" in out, out
    code, out = cli("export", "--run-dir", run, "--format", "mesh", "--voxel", "0")
    assert code == 2 and "--voxel 0.0" in out and "must be > 0" in out, out
    # a run directory without any poses
    empty = tmp_path / "b"
    build_run(empty, count=1, evaluate=False)
    for path in (empty / "run" / "manifests" / "poses").rglob("*.parquet"):
        path.unlink()
    code, out = cli("report", "--run-dir", empty / "run")
    assert code == 2 and "manifests/poses" in out and "no estimated poses" in out, out


def test_annotate_writes_the_report_as_its_last_step(tmp_path: Path) -> None:
    run, names = build_run(tmp_path, count=2, evaluate=False)
    data = tmp_path / "data"
    code, out = cli("annotate", "--dataset", "folder", "--root", data, "--run-dir", run, "--from", "export",
                    "--formats", "tum")
    assert code == 0, out
    assert "report: 2 written, 0 skipped, 0 failed" in out
    assert out.index("summary: evaluate") < out.index("summary: report")
    verdicts = {row[0]: row[1] for row in read_page(run / "report.html").rows}
    assert verdicts == {names[0]: "looks ok", names[1]: "likely failed"}
    code, out = cli("annotate", "--dataset", "folder", "--root", data, "--run-dir", run, "--from", "export",
                    "--until", "evaluate", "--formats", "tum")
    assert code == 0 and "summary: report" not in out
