"""Ground truth as poses, and the checks at the export boundary."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from manifests import column_to_matrices, to_table
from stages.export import ExportFormat, export_sequence, join_frames_and_poses, poses_from_ground_truth
from tests.export.frames_factory import make_frames, make_poses, random_trajectory


def test_poses_from_ground_truth_keeps_frames_with_gt(tmp_path: Path) -> None:
    truth = random_trajectory(5, np.random.default_rng(0))
    gt = [truth[0], None, truth[2], truth[3], None]
    frames = make_frames(tmp_path, gt)
    poses = poses_from_ground_truth(frames)
    assert poses.column("frame_index").to_pylist() == [0, 2, 3]
    assert set(poses.column("method").to_pylist()) == {"gt"}
    assert set(poses.column("pass").to_pylist()) == {0}
    np.testing.assert_allclose(poses.column("timestamp").to_numpy(), frames.column("timestamp").to_numpy()[[0, 2, 3]])
    mats, valid = column_to_matrices(poses.column("world_from_cam"))
    assert valid.all()
    np.testing.assert_array_equal(mats, truth[[0, 2, 3]])


def test_join_counts_skipped_frames(tmp_path: Path) -> None:
    truth = random_trajectory(6, np.random.default_rng(0))
    frames = make_frames(tmp_path, truth)
    posed = join_frames_and_poses(frames, make_poses(frames, truth, keep=[4, 0, 2]))  # any row order
    assert posed.frame_index.tolist() == [0, 2, 4]
    assert posed.num_skipped == 3
    np.testing.assert_array_equal(posed.world_from_cam, truth[[0, 2, 4]])


def test_no_pose_at_all_is_an_error(tmp_path: Path) -> None:
    frames = make_frames(tmp_path, None, n=3)
    with pytest.raises(ValueError, match="no frame has a pose"):
        export_sequence(ExportFormat.TUM, frames, poses_from_ground_truth(frames), tmp_path)


def test_pose_for_unknown_frame_is_an_error(tmp_path: Path) -> None:
    truth = random_trajectory(3, np.random.default_rng(0))
    frames = make_frames(tmp_path, truth)
    poses = make_poses(frames, truth)
    bad = to_table("poses", poses.to_pydict() | {"frame_index": [0, 1, 7]})
    with pytest.raises(ValueError, match=r"lacks: \[7\]"):
        join_frames_and_poses(frames, bad)


def test_mismatched_timestamp_is_an_error(tmp_path: Path) -> None:
    truth = random_trajectory(3, np.random.default_rng(0))
    frames = make_frames(tmp_path, truth)
    poses = make_poses(frames, truth)
    ts = poses.column("timestamp").to_pylist()
    bad = to_table("poses", poses.to_pydict() | {"timestamp": [ts[0], ts[1] + 0.5, ts[2]]})
    with pytest.raises(ValueError, match="frame 1 has timestamp"):
        join_frames_and_poses(frames, bad)


def test_other_sequence_is_an_error(tmp_path: Path) -> None:
    truth = random_trajectory(2, np.random.default_rng(0))
    frames = make_frames(tmp_path, truth)
    other = make_frames(tmp_path, truth, sequence="seq_b")
    with pytest.raises(ValueError, match="seq_b"):
        join_frames_and_poses(frames, make_poses(other, truth))


def test_non_rigid_pose_is_an_error(tmp_path: Path) -> None:
    truth = random_trajectory(3, np.random.default_rng(0))
    frames = make_frames(tmp_path, truth)
    scaled = truth.copy()
    scaled[1, :3, :3] *= 1.1
    with pytest.raises(ValueError, match="not rigid"):
        join_frames_and_poses(frames, make_poses(frames, scaled))


def test_unsafe_sequence_name_is_refused(tmp_path: Path) -> None:
    truth = random_trajectory(2, np.random.default_rng(0))
    frames = make_frames(tmp_path, truth)
    frames = to_table("frames", frames.to_pydict() | {"sequence": ["../evil"] * 2})
    with pytest.raises(ValueError, match="folder name"):
        export_sequence(ExportFormat.SCANNET, frames, poses_from_ground_truth(frames), tmp_path / "out")


def test_negative_runtime_is_refused(tmp_path: Path) -> None:
    truth = random_trajectory(2, np.random.default_rng(0))
    frames = make_frames(tmp_path, truth)
    with pytest.raises(ValueError, match="runtime_s"):
        export_sequence(ExportFormat.TUM, frames, poses_from_ground_truth(frames), tmp_path, runtime_s=-1.0)

