"""`annotate` on the embedded demo: renders it on first use, ingests it, poses every frame and scores it; its
ground truth scores exactly. Slow (the whole demo: about two minutes on 2 cores): `make test-slow`."""

from __future__ import annotations

from pathlib import Path

import pytest

from manifests import read_manifest
from stages.synth import DEMO_SEQUENCES

from .helpers import cli


@pytest.mark.slow
def test_annotate_demo_renders_ingests_and_exports(tmp_path: Path) -> None:
    data, run = tmp_path / "demo", tmp_path / "run"
    code, out = cli("annotate", "--dataset", "demo", "--root", data, "--run-dir", run, "--no-finetune")
    assert code == 0, out
    poses = read_manifest(run / "reports" / "rootsift-pass0.parquet", "evaluations")
    assert poses["num_estimated"].to_pylist() == poses["num_frames"].to_pylist()  # every frame posed
    easy = {r["sequence"]: r for r in poses.to_pylist()}["demo_easy"]
    assert easy["success"] and easy["ate_se3_cm"] < 1.0, easy
    table = read_manifest(run / "manifests" / "sequences.parquet", "sequences")
    assert table["name"].to_pylist() == sorted(DEMO_SEQUENCES)
    assert set(table["status"].to_pylist()) == {"ok"} and all(table["has_ground_truth"].to_pylist())
    assert cli("export", "--run-dir", run, "--format", "nerfstudio", "--source", "gt")[0] == 0
    assert cli("evaluate", "--run-dir", run, "--source", "gt")[0] == 0
    report = read_manifest(run / "reports" / "gt.parquet", "evaluations")
    assert all(report["success"].to_pylist()) and max(report["ate_se3_cm"].to_pylist()) < 1e-6
    code, out = cli("annotate", "--dataset", "demo", "--root", data, "--run-dir", run, "--no-finetune")
    assert code == 0 and "ingest: 0 written, 3 skipped, 0 failed" in out and "refine: 0 written, 3 skipped" in out
    code, out = cli("annotate", "--dataset", "demo", "--root", data, "--run-dir", run, "--seed", "1", "--no-finetune")
    assert code == 2 and "rendered with other settings" in out and "--force" in out
