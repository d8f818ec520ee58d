"""The report in a real browser: headless Chromium reads the sequence table back from the DOM and its
screenshot is a page, not a blank. The demo's (slow: the whole `annotate` of the demo) checks the three
demo sequences with their verdicts."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from stages.synth import DEMO_SEQUENCES
from tests.pipeline.helpers import cli

from .browser import dump_dom, screenshot
from .run_factory import build_run
from .test_report import read_page_text


def not_blank(path: Path) -> None:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert image is not None and image.shape[0] > 500 and image.shape[1] > 800
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.float64)
    background = np.median(grey)
    assert grey.std() > 20, "the screenshot is (nearly) one colour"
    assert np.mean(np.abs(grey - background) > 30) > 0.05, "too little is drawn on the page"
    assert len(np.unique(image.reshape(-1, 3), axis=0)) > 500, "no pictures rendered"


@pytest.fixture(scope="module")
def small_report(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[str]]:
    run, names = build_run(tmp_path_factory.mktemp("browser"))
    code, out = cli("report", "--run-dir", run)
    assert code == 0, out
    return run / "report.html", names


def test_chromium_reads_the_sequence_table(small_report: tuple[Path, list[str]]) -> None:
    page, names = small_report
    reader = read_page_text(dump_dom(page))
    verdicts = {row[0]: row[1] for row in reader.rows}
    assert verdicts == {names[0]: "looks ok", names[1]: "likely failed", names[2]: "looks ok"}


def test_chromium_screenshot_is_not_blank(small_report: tuple[Path, list[str]], tmp_path: Path) -> None:
    page, _ = small_report
    not_blank(screenshot(page, tmp_path / "report.png"))


@pytest.mark.slow
def test_demo_report_in_chromium(tmp_path: Path) -> None:
    data, run = tmp_path / "demo", tmp_path / "run"
    code, out = cli("annotate", "--dataset", "demo", "--root", data, "--run-dir", run)
    assert code == 0, out
    page = run / "report.html"
    assert page.is_file()
    reader = read_page_text(dump_dom(page))
    verdicts = {row[0]: row[1] for row in reader.rows}
    assert sorted(verdicts) == sorted(DEMO_SEQUENCES)
    assert set(verdicts.values()) <= {"looks ok", "likely failed"}
    not_blank(screenshot(page, tmp_path / "demo.png"))
