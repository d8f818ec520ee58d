"""Real TUM data: ground truth scores perfectly against itself, also through an exported TUM file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from manifests import to_table
from stages.evaluate import evaluate_trajectory, evaluate_tum_file, summarize_evaluations, trajectory_from_poses
from stages.export import ExportFormat, export_sequence, poses_from_ground_truth
from tests.export.frames_factory import frames_from_tum_sample


def test_tum_sample_ground_truth_against_itself(tum_sample: Path, tmp_path: Path) -> None:
    frames, valid = frames_from_tum_sample(tum_sample)
    seq = frames.column("sequence")[0].as_py()
    poses = poses_from_ground_truth(frames)
    row = evaluate_trajectory(seq, frames, trajectory_from_poses(poses), method="gt", pass_=0, source="frames")
    assert row["ate_se3_cm"] == pytest.approx(0, abs=1e-9)
    assert row["num_frames"] == row["num_estimated"] == int(valid.sum())
    assert row["success"]

    (path,) = export_sequence(ExportFormat.TUM, frames, poses, tmp_path)
    from_file = evaluate_tum_file(seq, frames, path, method="gt-file")
    assert from_file["ate_se3_cm"] == pytest.approx(0, abs=1e-3)
    assert from_file["success"]

    # Drop the last second of poses: the held pose makes the ATE grow and the run fail.
    ts = np.asarray(poses.column("timestamp").to_numpy())
    lost = poses.filter(np.asarray(ts < ts[-1] - 1.0))
    tail = evaluate_trajectory(seq, frames, trajectory_from_poses(lost), method="lost", pass_=0, source="frames")
    assert tail["ate_se3_cm"] > 0.1 and not tail["success"]

    summary = summarize_evaluations(to_table("evaluations", [row]))
    assert summary.successes == 1 and summary.auc[2.0] == pytest.approx(2.0, abs=1e-9)
