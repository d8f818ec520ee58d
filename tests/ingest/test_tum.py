"""TUM RGB-D reader: timestamp association, camera intrinsics from the name, the real fr1 sample."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from manifests import DISTORTION_FIELDS, column_to_matrices
from stages.common import InputError, interpolate_trajectory, read_tum_trajectory
from stages.ingest import IngestConfig, SequenceRef, discover_sequences, ingest_sequence
from stages.ingest.association import associate_timestamps
from stages.ingest.intrinsics import TUM_DISTORTION, TUM_INTRINSICS, tum_camera_from_name
from tests.ingest.fake_eth3d import known_pose, write_tum_sequence


def _ingest(folder: Path, **conf: object):
    return ingest_sequence(SequenceRef(folder.name, folder, "unknown"), "tum", IngestConfig(**conf))  # type: ignore[arg-type]


def test_association_nearest_one_to_one_in_order() -> None:
    rgb = np.array([0.000, 0.033, 0.066, 0.100, 0.200])
    depth = np.array([0.010, 0.030, 0.045, 0.150, 0.219])
    # 0.000 -> 0.010 (10 ms); 0.033 -> 0.030 (3 ms; 0.045 is 12 ms); 0.066 -> 0.045? 21 ms: no;
    # 0.100: nothing within 20 ms; 0.200 -> 0.219 (19 ms)
    assert associate_timestamps(rgb, depth, 0.02) == [(0, 0), (1, 1), (4, 4)]


def test_association_each_depth_used_once() -> None:
    rgb = np.array([1.000, 1.012])
    depth = np.array([1.010])  # nearest to both; the closer rgb (1.012, 2 ms) wins
    assert associate_timestamps(rgb, depth, 0.02) == [(1, 0)]


def test_association_bound_is_strict() -> None:
    assert associate_timestamps(np.array([0.0]), np.array([0.02]), 0.02) == []
    assert associate_timestamps(np.array([0.0]), np.array([0.0199]), 0.02) == [(0, 0)]


@pytest.mark.parametrize(
    ("name", "camera"),
    [
        ("rgbd_dataset_freiburg1_rpy", 1),
        ("tum_fr1_rpy_head", 1),
        ("rgbd_dataset_freiburg2_xyz", 2),
        ("FR3_office", 3),
        ("fr10_thing", None),
        ("my_kitchen", None),
        ("fr1_vs_fr2", None),  # ambiguous
    ],
)
def test_camera_from_name(name: str, camera: int | None) -> None:
    assert tum_camera_from_name(name) == camera


def test_synthetic_tum_sequence(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    rgb_ts = 2000.0 + np.arange(6) / 30.0
    depth_ts = np.delete(rgb_ts, 2) + 0.004  # frame 2 has no depth
    gt_ts = np.arange(1999.9, 2000.3, 0.01)
    folder = write_tum_sequence(tmp_path, "rgbd_dataset_freiburg3_fake", rgb_ts, depth_ts, gt_ts)
    with caplog.at_level(logging.WARNING, logger="syncpose.ingest"):
        out = _ingest(folder)
    # fr3 images are undistorted: the only warning is the rgb image left without depth
    assert [r.getMessage() for r in caplog.records] == [
        "rgbd_dataset_freiburg3_fake: 1 of 6 rgb images have no depth within 20 ms"
    ]
    assert out.sequence["num_frames"] == 5 and out.sequence["has_ground_truth"]
    assert (out.sequence["fx"], out.sequence["fy"], out.sequence["cx"], out.sequence["cy"]) == TUM_INTRINSICS[3]
    np.testing.assert_allclose(out.frames.column("timestamp").to_numpy(), np.delete(rgb_ts, 2))
    np.testing.assert_allclose(out.frames.column("depth_timestamp").to_numpy(), depth_ts)
    poses, valid = column_to_matrices(out.frames.column("gt_world_from_cam"))
    assert valid.all()
    for pose, t in zip(poses, np.delete(rgb_ts, 2)):
        np.testing.assert_allclose(pose, known_pose(t), atol=1e-6)


def test_distorted_camera_records_its_distortion(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    folder = write_tum_sequence(tmp_path, "rgbd_dataset_freiburg2_fake")
    with caplog.at_level(logging.WARNING, logger="syncpose.ingest"):
        out = _ingest(folder)
    assert not [r for r in caplog.records if "distort" in r.getMessage()]  # recorded, not ignored
    assert out.sequence["fx"] == TUM_INTRINSICS[2][0]
    row = out.frames.slice(0, 1).to_pylist()[0]
    assert tuple(row[name] for name in DISTORTION_FIELDS) == TUM_DISTORTION[2]
    undistorted = _ingest(write_tum_sequence(tmp_path / "fr3", "rgbd_dataset_freiburg3_fake"))
    assert undistorted.frames.column("k1").null_count == undistorted.frames.num_rows


def test_unknown_camera_without_calibration_is_an_error(tmp_path: Path) -> None:
    folder = write_tum_sequence(tmp_path, "my_kitchen")
    with pytest.raises(InputError, match="cannot tell the TUM camera from the folder name 'my_kitchen'") as info:
        _ingest(folder)
    assert info.value.path == folder.absolute()
    # calibration.txt or explicit intrinsics make it usable
    assert _ingest(folder, intrinsics=(500.0, 500.0, 16.0, 12.0)).sequence["fx"] == 500.0
    (folder / "calibration.txt").write_text("400 401 15.5 11.5\n")
    assert _ingest(folder).sequence["fy"] == 401.0


def test_no_pairs_within_bound(tmp_path: Path) -> None:
    rgb_ts = 3000.0 + np.arange(3) * 0.1
    folder = write_tum_sequence(tmp_path, "fr3_far", rgb_ts, rgb_ts + 0.03)
    with pytest.raises(InputError, match="no rgb/depth pairs within 20 ms"):
        _ingest(folder)
    assert _ingest(folder, max_association_dt=0.04).sequence["num_frames"] == 3


def test_missing_depth_list(tmp_path: Path) -> None:
    folder = write_tum_sequence(tmp_path, "fr3_x")
    (folder / "depth.txt").unlink()
    with pytest.raises(InputError, match="file does not exist") as info:
        _ingest(folder)
    assert info.value.path == folder.absolute() / "depth.txt"


def test_real_tum_sample(tum_sample: Path) -> None:
    refs = discover_sequences("tum", tum_sample, None)
    assert [(r.name, r.split) for r in refs] == [("tum_fr1_rpy_head", "train")]
    out = ingest_sequence(refs[0], "tum", IngestConfig())
    row, frames = out.sequence, out.frames
    # 151 rgb and 151 depth images; each rgb has exactly one depth within 20 ms (checked by brute force)
    rgb_ts = np.array([float(l.split()[0]) for l in (tum_sample / "rgb.txt").read_text().splitlines() if not l.startswith("#")])
    depth_ts = np.array([float(l.split()[0]) for l in (tum_sample / "depth.txt").read_text().splitlines() if not l.startswith("#")])
    close = np.abs(rgb_ts[:, None] - depth_ts[None]) < 0.02
    assert close.sum(axis=1).max() == 1 and close.sum(axis=0).max() == 1
    assert row["num_frames"] == frames.num_rows == int(close.sum()) == 151
    assert (row["width"], row["height"], row["depth_scale"]) == (640, 480, 5000.0)
    assert (row["fx"], row["fy"], row["cx"], row["cy"]) == (517.306408, 516.469215, 318.643040, 255.313989)
    dt = frames.column("depth_timestamp").to_numpy() - frames.column("timestamp").to_numpy()
    assert np.all(np.abs(dt) < 0.02)
    assert np.all(np.diff(frames.column("timestamp").to_numpy()) > 0)
    # ground truth (100 Hz) covers every frame and matches an independent interpolation
    poses, valid = column_to_matrices(frames.column("gt_world_from_cam"))
    assert row["has_ground_truth"] and valid.all()
    expected, ok = interpolate_trajectory(read_tum_trajectory(tum_sample / "groundtruth.txt"), rgb_ts, max_gap=1 / 75)
    assert ok.all()
    np.testing.assert_allclose(poses, expected, atol=1e-12)
    np.testing.assert_allclose(poses[:, :3, :3] @ poses[:, :3, :3].transpose(0, 2, 1), np.broadcast_to(np.eye(3), (151, 3, 3)), atol=1e-9)
    # the motion is mostly rotation: ~mm per frame, well under 5 cm between neighbours
    assert np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).max() < 0.05
    assert Path(frames.column("rgb_path")[0].as_py()).is_file() and Path(frames.column("depth_path")[0].as_py()).is_file()
