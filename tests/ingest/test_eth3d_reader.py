"""ETH3D-layout reader on tiny synthetic sequences with known answers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from manifests import column_to_matrices, read_manifest, write_manifest
from stages.ingest import IngestConfig, SequenceRef, discover_sequences, ingest_sequence
from tests.ingest.fake_eth3d import CALIBRATION, HEIGHT, WIDTH, frame_timestamps, known_pose, write_eth3d_sequence, write_groundtruth


def _ref(folder: Path, split: str = "train") -> SequenceRef:
    return SequenceRef(folder.name, folder, split)


@pytest.mark.parametrize("dataset", ["eth3d", "folder", "demo"])
def test_reads_eth3d_layout(tmp_path: Path, dataset: str) -> None:
    folder = write_eth3d_sequence(tmp_path, "seq_a", num_frames=4)
    out = ingest_sequence(_ref(folder), dataset, IngestConfig())
    row = out.sequence
    assert row["status"] == "ok" and row["error"] is None
    assert (row["name"], row["dataset"], row["split"], row["num_frames"]) == ("seq_a", dataset, "train", 4)
    assert (row["width"], row["height"]) == (WIDTH, HEIGHT)
    assert (row["fx"], row["fy"], row["cx"], row["cy"]) == CALIBRATION  # stored as is (ETH3D convention)
    assert row["depth_scale"] == 5000.0 and row["has_ground_truth"] is True
    assert row["source"] == folder.absolute().as_posix()

    frames = out.frames
    assert frames.num_rows == 4
    assert frames.column("index").to_pylist() == [0, 1, 2, 3]
    np.testing.assert_allclose(frames.column("timestamp").to_numpy(), frame_timestamps(4))
    np.testing.assert_allclose(frames.column("depth_timestamp").to_numpy(), frame_timestamps(4) + 0.001)
    rgb_paths = frames.column("rgb_path").to_pylist()
    assert all(Path(p).is_absolute() and Path(p).is_file() for p in rgb_paths)
    assert rgb_paths[1] == (folder / f"rgb/{frame_timestamps(4)[1]:.6f}.png").as_posix()
    assert set(frames.column("width").to_pylist()) == {WIDTH}
    poses, valid = column_to_matrices(frames.column("gt_world_from_cam"))
    assert valid.all()
    for pose, t in zip(poses, frame_timestamps(4)):
        np.testing.assert_allclose(pose, known_pose(t), atol=1e-7)


def test_rows_round_trip_through_manifests(tmp_path: Path) -> None:
    folder = write_eth3d_sequence(tmp_path, "seq_a")
    out = ingest_sequence(_ref(folder), "eth3d", IngestConfig())
    write_manifest("sequences", [out.sequence], tmp_path / "sequences.parquet")
    write_manifest("frames", out.frames, tmp_path / "frames.parquet")
    assert read_manifest(tmp_path / "sequences.parquet", "sequences").to_pylist() == [out.sequence]
    assert read_manifest(tmp_path / "frames.parquet", "frames").num_rows == 4


def test_ground_truth_is_interpolated_and_gaps_are_null(tmp_path: Path) -> None:
    folder = write_eth3d_sequence(tmp_path, "seq_a", num_frames=5, groundtruth=False)
    stamps = frame_timestamps(5)  # 1000.0, 1000.1, ..., 1000.4
    # Samples every 10 ms around frames 1-2 only, offset by 3 ms, and a 50 ms gap around frame 3.
    gt_ts = np.concatenate([np.arange(1000.053, 1000.253, 0.01), [1000.275, 1000.325]])
    write_groundtruth(folder / "groundtruth.txt", gt_ts)
    frames = ingest_sequence(_ref(folder), "eth3d", IngestConfig()).frames
    poses, valid = column_to_matrices(frames.column("gt_world_from_cam"))
    assert valid.tolist() == [False, True, True, False, False]  # 0: before, 3: gap > 1/75 s, 4: after
    for k in (1, 2):
        # linear in position, slerp in rotation: exact for constant velocity and constant turn rate
        np.testing.assert_allclose(poses[k], known_pose(stamps[k]), atol=1e-6)
    # a looser gap bound accepts frame 3
    frames = ingest_sequence(_ref(folder), "eth3d", IngestConfig(gt_max_gap=0.06)).frames
    _, valid = column_to_matrices(frames.column("gt_world_from_cam"))
    assert valid.tolist() == [False, True, True, True, False]


def test_without_ground_truth(tmp_path: Path) -> None:
    folder = write_eth3d_sequence(tmp_path, "seq_b", groundtruth=False)
    out = ingest_sequence(_ref(folder, "unknown"), "eth3d", IngestConfig())
    assert out.sequence["has_ground_truth"] is False
    assert out.frames.column("gt_world_from_cam").null_count == 4


def test_explicit_intrinsics_override_calibration(tmp_path: Path) -> None:
    folder = write_eth3d_sequence(tmp_path, "seq_a", calibration=None)
    out = ingest_sequence(_ref(folder), "folder", IngestConfig(intrinsics=(30.0, 31.0, 16.0, 12.0)))
    assert (out.sequence["fx"], out.sequence["fy"], out.sequence["cx"], out.sequence["cy"]) == (30.0, 31.0, 16.0, 12.0)
    assert out.frames.column("fx").to_pylist() == [30.0] * 4


@pytest.mark.parametrize("mode", ["header", "decode", "none"])
def test_image_check_modes_agree_on_good_data(tmp_path: Path, mode: str) -> None:
    folder = write_eth3d_sequence(tmp_path, "seq_a", width=40, height=30)
    out = ingest_sequence(_ref(folder), "eth3d", IngestConfig(verify_images=mode))
    assert (out.sequence["width"], out.sequence["height"]) == (40, 30)


def test_frame_paths_come_from_associated_txt(tmp_path: Path) -> None:
    folder = write_eth3d_sequence(tmp_path, "seq_a", num_frames=4)
    lines = (folder / "associated.txt").read_text().splitlines()
    (folder / "associated.txt").write_text("\n".join([lines[0], lines[2], lines[3]]) + "\n")  # frame 1 unpaired
    frames = ingest_sequence(_ref(folder), "eth3d", IngestConfig()).frames
    np.testing.assert_allclose(frames.column("timestamp").to_numpy(), frame_timestamps(4)[[0, 2, 3]])
    assert frames.column("index").to_pylist() == [0, 1, 2]


def test_discovered_sequences_ingest(tmp_path: Path) -> None:
    for name in ("b_seq", "a_seq"):
        write_eth3d_sequence(tmp_path, name)
    refs = discover_sequences("eth3d", tmp_path, None)
    assert [r.name for r in refs] == ["a_seq", "b_seq"]
    assert [ingest_sequence(r, "eth3d", IngestConfig()).sequence["num_frames"] for r in refs] == [4, 4]


def test_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="verify_images"):
        IngestConfig(verify_images="full")
    with pytest.raises(ValueError, match="intrinsics"):
        IngestConfig(intrinsics=(0.0, 1.0, 2.0, 3.0))
    with pytest.raises(ValueError, match="dataset kind"):
        ingest_sequence(SequenceRef("x", Path("."), "unknown"), "scannet", IngestConfig())


def test_long_sequences_show_progress(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from stages.ingest import reader

    monkeypatch.setattr(reader, "PROGRESS_MIN_FRAMES", 2)
    folder = write_eth3d_sequence(tmp_path, "seq_a", num_frames=3)
    assert ingest_sequence(_ref(folder), "eth3d", IngestConfig()).frames.num_rows == 3
