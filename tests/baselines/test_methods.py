"""Each baseline on a short synthetic sequence, posed to a stated tolerance (in this process, no isolation).

Measured on this machine (2 CPU cores) with seed 3: open3d 0.36 cm SE(3) ATE (160x120); colmap 0.78 cm,
glomap 0.16 cm, orbslam3 2.5 cm (320x240). The tolerances leave room for thread-order effects.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from manifests import read_manifest
from stages.baselines import BaselineConfig, estimate, unavailable_reason
from stages.baselines.colmap import camera_model
from stages.baselines.frames import SequenceFrames

from .helpers import score


def _config(tmp_path: Path) -> BaselineConfig:
    config = BaselineConfig(num_threads=2, seed=0)
    config.orbslam3.cache_dir = str(tmp_path / "orbvoc")
    return config


def test_open3d_poses_a_short_sequence(small_sequence: Path, tmp_path: Path) -> None:
    frames = read_manifest(small_sequence, "frames")
    result = estimate("open3d", frames, _config(tmp_path))
    assert result.num_posed == frames.num_rows == 12
    assert result.info["tracking_losses"] == 0
    row = score(frames, result)
    assert row["ate_se3_cm"] < 1.5 and row["rot_err_mean_deg"] < 1.0
    assert row["success"] and not row["trivial"]


@pytest.mark.parametrize("method, tolerance_cm", [("colmap", 2.0), ("glomap", 2.0)])
def test_sfm_poses_a_short_sequence_at_metric_scale(method: str, tolerance_cm: float, medium_sequence: Path,
                                                    tmp_path: Path) -> None:
    frames = read_manifest(medium_sequence, "frames")
    result = estimate(method, frames, _config(tmp_path))
    assert result.info["registered"] == result.num_posed == 12
    assert result.info["models"] >= 1 and result.info["camera_model"] == "PINHOLE"
    assert result.info["pairing"] == "exhaustive"  # 12 <= exhaustive_max_frames
    row = score(frames, result)
    assert row["ate_se3_cm"] < tolerance_cm  # SE(3): the scale from depth is right
    assert row["sim3_scale"] == pytest.approx(1.0, abs=0.1)
    assert row["rot_err_mean_deg"] < 1.0


@pytest.mark.skipif(unavailable_reason("orbslam3") is not None, reason="pyorbslam3 not installed (extra orbslam3)")
def test_orbslam3_poses_a_short_sequence_with_its_own_vocabulary(medium_sequence: Path, tmp_path: Path) -> None:
    frames = read_manifest(medium_sequence, "frames")
    config = _config(tmp_path)
    result = estimate("orbslam3", frames, config)
    assert result.num_posed == 12 and result.info["maps"] == 1 and result.info["tracking_losses"] == 0
    assert result.info["vocabulary"].startswith("self-built from 12 frames")
    assert list((tmp_path / "orbvoc").glob("orbvoc-*.txt"))  # cached for the next run
    row = score(frames, result)
    assert row["ate_se3_cm"] < 4.0 and row["rot_err_mean_deg"] < 2.0


def test_colmap_camera_models_follow_the_frames_calibration(medium_sequence: Path) -> None:
    seq = SequenceFrames.from_table(read_manifest(medium_sequence, "frames"))
    model, params = camera_model(seq)
    assert model == "PINHOLE" and params == [seq.fx, seq.fy, seq.cx + 0.5, seq.cy + 0.5]  # COLMAP pixel centres
    tum = SequenceFrames(**{**seq.__dict__, "distortion": (0.26, -0.95, -0.005, 0.003, 1.16)})
    model, params = camera_model(tum)
    assert model == "FULL_OPENCV" and params[4:9] == [0.26, -0.95, -0.005, 0.003, 1.16] and params[9:] == [0, 0, 0]
    no_k3 = SequenceFrames(**{**seq.__dict__, "distortion": (0.1, -0.2, 0.0, 0.0, 0.0)})
    assert camera_model(no_k3)[0] == "OPENCV"


def test_unposed_frames_are_nan_rows() -> None:
    from stages.baselines import BaselineResult

    poses = np.tile(np.eye(4), (4, 1, 1))
    poses[2] = np.nan
    result = BaselineResult(poses)
    assert result.posed.tolist() == [True, True, False, True] and result.num_posed == 3
    with pytest.raises(ValueError, match="N x 4 x 4"):
        BaselineResult(np.eye(4))


def test_orbslam3_trajectory_lines_repeating_a_timestamp_keep_the_last(tmp_path: Path) -> None:
    from stages.baselines.orbslam3 import drop_repeated_stamps
    from stages.common import read_tum_trajectory

    path = tmp_path / "trajectory.txt"
    path.write_text("1.0 0 0 0 0 0 0 1\n1.5 1 0 0 0 0 0 1\n1.5 2 0 0 0 0 0 1\n2.0 3 0 0 0 0 0 1\n")
    assert drop_repeated_stamps(path) == 1
    saved = read_tum_trajectory(path)
    assert list(saved.timestamps) == [1.0, 1.5, 2.0] and saved.world_from_cam[1][0, 3] == 2.0
    assert drop_repeated_stamps(path) == 0
