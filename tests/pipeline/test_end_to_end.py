"""ingest -> export --source gt -> evaluate, on the real TUM sample and on a folder in ETH3D layout."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from manifests import read_manifest
from stages.common import Trajectory, format_tum_trajectory, read_tum_trajectory
from tests.ingest.fake_eth3d import write_eth3d_sequence

from .helpers import cli

FORMATS = ("tum", "colmap", "nerfstudio", "scannet")


def _report(run: Path, label: str) -> dict[str, dict]:
    table = read_manifest(run / "reports" / f"{label}.parquet", "evaluations")
    return {row["sequence"]: row for row in table.to_pylist()}


def test_tum_sample_ground_truth_against_itself_is_exact(tum_sample: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    code, out = cli("ingest", "--dataset", "tum", "--root", tum_sample, "--run-dir", run)
    assert code == 0, out
    for fmt in FORMATS:
        code, out = cli("export", "--run-dir", run, "--format", fmt, "--source", "gt")
        assert code == 0, out
    exported = run / "exports" / "gt" / "tum" / "tum_fr1_rpy_head.txt"
    assert len(read_tum_trajectory(exported)) == 151
    assert (run / "exports" / "gt" / "colmap" / "tum_fr1_rpy_head" / "sparse" / "0" / "images.bin").exists()
    code, out = cli("evaluate", "--run-dir", run, "--trajectory", exported.parent)
    assert code == 0, out
    row = _report(run, "file-tum")["tum_fr1_rpy_head"]
    assert row["success"] and row["num_estimated"] == row["num_frames"] == 151
    assert row["ate_se3_cm"] == pytest.approx(0.0, abs=1e-6)
    assert row["ate_sim3_cm"] == pytest.approx(0.0, abs=1e-6)
    assert "tum_fr1_rpy_head" in (run / "reports" / "file-tum.md").read_text()
    code, out = cli("export", "--run-dir", run, "--format", "tum", "--source", "gt")
    assert code == 0 and "Skipping export/gt-tum/tum_fr1_rpy_head: nothing changed" in out


def test_folder_dataset_perturbed_trajectory_scores_the_perturbation(tmp_path: Path) -> None:
    data, run = tmp_path / "data", tmp_path / "run"
    write_eth3d_sequence(data, "walk", num_frames=8)
    assert cli("ingest", "--dataset", "folder", "--root", data, "--run-dir", run)[0] == 0
    assert cli("export", "--run-dir", run, "--format", "tum", "--source", "gt")[0] == 0
    truth = read_tum_trajectory(run / "exports" / "gt" / "tum" / "walk.txt")
    # The camera centres lie on a line along x; a +-d offset along z with the sign pattern
    # (+ - - +)(+ - - +) is orthogonal to both 1 and the frame index, so no rigid alignment removes
    # any of it: the SE(3) ATE is exactly d.
    d = 0.035
    poses = truth.world_from_cam.copy()
    poses[:, 2, 3] += d * np.array([1, -1, -1, 1, 1, -1, -1, 1])
    perturbed = tmp_path / "perturbed.txt"
    perturbed.write_text(format_tum_trajectory(Trajectory(truth.timestamps, poses)))
    code, out = cli("evaluate", "--run-dir", run, "--trajectory", perturbed, "--label", "perturbed")
    assert code == 0, out
    row = _report(run, "perturbed")["walk"]
    assert row["ate_se3_cm"] == pytest.approx(100 * d, abs=1e-4)
    assert row["success"]
    # Losing the tail: the last 3 poses are missing, the held last pose is penalised and it is no success.
    partial = tmp_path / "walk.txt"
    partial.write_text(format_tum_trajectory(Trajectory(truth.timestamps[:5], truth.world_from_cam[:5])))
    code, out = cli("evaluate", "--run-dir", run, "--trajectory", partial)
    assert code == 0, out
    row = _report(run, "file-walk")["walk"]
    assert row["num_estimated"] == 5 and not row["success"] and row["ate_se3_cm"] > 1.0


def test_export_without_estimates_says_so(tmp_path: Path) -> None:
    data, run = tmp_path / "data", tmp_path / "run"
    write_eth3d_sequence(data, "walk", num_frames=4)
    assert cli("ingest", "--dataset", "folder", "--root", data, "--run-dir", run)[0] == 0
    code, out = cli("export", "--run-dir", run, "--format", "tum")
    assert code == 2 and "no estimated poses" in out and "--source gt" in out
