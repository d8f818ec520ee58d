"""The colour-to-depth offset from depth outlines on colour edges, and depth re-registered with it."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest

from manifests import read_manifest, write_manifest
from stages.common.depth_registration import register_depth
from stages.common.rgbd import load_depth
from stages.ingest import IngestConfig, SequenceRef, ingest_sequence
from stages.ingest.depth_calibration import (DepthCalibrationConfig, calibrate_sequence, depth_outline_points,
                                             with_depth_calibration)
from stages.synth import family_config, write_sequence
from stages.synth.writer import colour_from_depth

K = np.array([[262.5, 0.0, 159.5], [0.0, 262.5, 119.5], [0.0, 0.0, 1.0]])


def _offset(rotvec_deg: tuple[float, float, float], t_m: tuple[float, float, float]) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = cv2.Rodrigues(np.radians(np.asarray(rotvec_deg, dtype=np.float64)))[0]
    out[:3, 3] = t_m
    return out


def _plane_depth(camera_from_plane: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """[H x W] depth of the plane z = 0 of ``camera_from_plane`` along each pixel ray of K (0 behind)."""
    h, w = shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    normal, origin = camera_from_plane[:3, 2], camera_from_plane[:3, 3]
    z = (normal @ origin) / (rays @ normal)
    return np.where(z > 0, z, 0.0)


def _render(tmp_path: Path, family: str, seed: int, frames: int = 8) -> Path:
    return write_sequence(tmp_path / family, family_config(family, num_frames=frames, width=320, height=240), seed)


def _frames(folder: Path):  # noqa: ANN202 - a pyarrow table
    return ingest_sequence(SequenceRef(folder.name, folder, "train"), "folder", IngestConfig()).frames


def test_identity_registration_leaves_depth_as_it_is() -> None:
    rng = np.random.default_rng(0)
    depth = rng.uniform(1.0, 3.0, size=(24, 32)).astype(np.float32)
    depth[5:8, 10:12] = 0.0
    out = register_depth(depth, K, np.eye(4))
    np.testing.assert_allclose(out, depth, atol=1e-6)


def test_registered_depth_is_the_plane_the_colour_camera_sees() -> None:
    plane_in_colour = _offset((20.0, -15.0, 0.0), (0.1, -0.05, 2.0))  # a slanted wall 2 m away
    colour_from_depth_ = _offset((0.6, -0.5, 0.6), (0.025, -0.012, 0.008))
    depth_camera_sees = _plane_depth(np.linalg.inv(colour_from_depth_) @ plane_in_colour, (240, 320))
    truth = _plane_depth(plane_in_colour, (240, 320))
    out = register_depth(depth_camera_sees, K, colour_from_depth_)
    inner = np.zeros_like(out, dtype=bool)
    inner[20:-20, 20:-20] = True
    assert (out[inner] > 0).mean() > 0.99
    error = np.abs(out - truth)[inner & (out > 0)]
    assert np.median(error) < 1e-4 and error.max() < 2e-3  # metres; unregistered the pixels are cm apart
    assert np.median(np.abs(depth_camera_sees - truth)[inner]) > 5e-3


def test_outlines_lie_midway_across_the_dropped_pixels() -> None:
    depth = np.full((40, 40), 3.0)
    depth[:, :20] = 1.0  # a near surface on the left, its edge between columns 19 and 20
    depth[:, 19:21] = 0.0  # the mixed pixels on both sides dropped, as sensors do
    points = depth_outline_points(depth, K)
    assert len(points) > 0
    columns = K[0, 0] * points[:, 0] / points[:, 2] + K[0, 2]
    np.testing.assert_allclose(columns, 19.5)
    np.testing.assert_allclose(points[:, 2], 1.0)


def test_a_misregistered_depth_is_found_and_applied(tmp_path: Path) -> None:
    folder = _render(tmp_path, "misregistered_depth_large", seed=7)
    truth = colour_from_depth(family_config("misregistered_depth_large"))
    calib = calibrate_sequence(_frames(folder).to_pylist(), DepthCalibrationConfig(mode="auto"))
    assert calib is not None and calib.applied, calib.reason
    assert calib.gain > 0.3 and calib.share_better == 1.0
    assert abs(calib.offset_deg() - 0.985) < 0.25 * 0.985
    angle = np.degrees(np.linalg.norm(cv2.Rodrigues(truth[:3, :3].T @ calib.colour_from_depth[:3, :3])[0]))
    assert angle < 0.35  # of a 1 degree offset
    assert 0.5 * 0.0289 < calib.offset_m() < 1.5 * 0.0289


def test_registered_depth_is_left_alone(tmp_path: Path) -> None:
    folder = _render(tmp_path, "easy", seed=4)
    calib = calibrate_sequence(_frames(folder).to_pylist())
    assert calib is not None and not calib.applied, calib.reason
    assert calib.gain < 0.1 and calib.reason.startswith("not applied")


@pytest.fixture(scope="module")
def misregistered(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _render(tmp_path_factory.mktemp("calib"), "misregistered_depth", seed=6, frames=6)


def test_ingest_records_the_offset_and_every_reader_gets_registered_depth(misregistered: Path, tmp_path: Path) -> None:
    frames = _frames(misregistered)
    row = {"name": misregistered.name}
    out, recorded = with_depth_calibration(frames, row, DepthCalibrationConfig(mode="auto"))
    assert recorded["depth_registration"].startswith("applied")
    assert 0.005 < recorded["depth_offset_m"] < 0.03 and recorded["depth_offset_estimate"] is not None
    path = write_manifest("frames", out, tmp_path / "frames.parquet")
    rows = read_manifest(path, "frames").to_pylist()
    assert all(r["colour_from_depth"] == rows[0]["colour_from_depth"] for r in rows)
    offset = np.asarray(rows[0]["colour_from_depth"]).reshape(4, 4)
    raw = cv2.imread(rows[2]["depth_path"], cv2.IMREAD_UNCHANGED).astype(np.float32) / np.float32(rows[2]["depth_scale"])
    np.testing.assert_array_equal(load_depth(rows[2]), register_depth(raw, K, offset))
    assert not np.array_equal(load_depth(rows[2]), raw)


def test_the_default_records_without_applying_and_off_skips(misregistered: Path) -> None:
    frames = _frames(misregistered)
    out, recorded = with_depth_calibration(frames, {"name": "x"}, DepthCalibrationConfig())
    assert recorded["depth_registration"].startswith("recorded, not applied")
    assert out.column("colour_from_depth").null_count == out.num_rows
    same, untouched = with_depth_calibration(frames, {"name": "x"}, DepthCalibrationConfig(mode="off"))
    assert untouched == {"name": "x"} and same.equals(frames)
    with pytest.raises(ValueError, match="mode"):
        DepthCalibrationConfig(mode="always")


def test_lens_distortion_is_not_estimated(misregistered: Path) -> None:
    rows = _frames(misregistered).to_pylist()
    for r in rows:
        r["k1"] = 0.1
    calib = calibrate_sequence(rows)
    assert calib is not None and not calib.applied and "distortion" in calib.reason


def test_the_quality_offset_is_the_joint_one_after_the_registration() -> None:
    from pipeline.steps.estimate_steps import calibration_columns
    from stages.refine.joint import Calibration
    from stages.refine.refine import RefineOutcome

    registration = _offset((0.4, -0.3, 0.5), (0.012, -0.006, 0.004))
    joint = _offset((0.0, 0.0, 0.2), (0.001, 0.0, 0.0))
    outcome = RefineOutcome(np.tile(np.eye(4), (2, 1, 1)), "bundle", None, None, None, "why", Calibration(joint))
    columns = calibration_columns(outcome, [float(v) for v in registration.ravel()])
    np.testing.assert_allclose(np.reshape(columns["calib_colour_from_depth"], (4, 4)), joint @ registration)
    alone = calibration_columns(dataclasses.replace(outcome, calibration=None), list(registration.ravel()))
    np.testing.assert_allclose(alone["calib_offset_m"], np.linalg.norm(registration[:3, 3]))
    assert "calib_offset_m" not in calibration_columns(dataclasses.replace(outcome, calibration=None))


def test_a_failing_estimate_does_not_fail_ingest(misregistered: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import stages.ingest.depth_calibration as module

    def broken(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        raise ValueError("x0 is infeasible")

    monkeypatch.setattr(module, "estimate_offset", broken)
    frames = _frames(misregistered)
    out, recorded = with_depth_calibration(frames, {"name": "x"}, DepthCalibrationConfig(mode="auto"))
    assert recorded["depth_registration"] == "not estimated: x0 is infeasible"
    assert recorded["depth_offset_estimate"] is None and out.equals(frames)
