"""The geometric second chance: close pairs registered from depth alone, and the alignments that fitness would
accept wrongly indoors (one dominant plane, geometry that slides, disagreement with the appearance matches)
refused; blank frames in a sequence registered by geometry instead of interpolated."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa

from manifests import column_to_matrices
from stages.common.registration import PairRegistration, RegistrationConfig
from stages.common.rgbd import Camera, load_depth
from stages.features import FeatureConfig, extract_sequence
from stages.match import MatchStageConfig, match_sequence
from stages.match.geometric import GeometricConfig, _voxel_downsample, cloud_from_points, make_cloud, register_geometric

from .conftest import ingest

RNG_SEED = 5


def _rejected(i: int, j: int, transform: np.ndarray | None = None, inliers: int = 0) -> PairRegistration:
    return PairRegistration(i, j, np.eye(4) if transform is None else transform, inliers, inliers, 0.0, None, 0.0,
                            False, "too few inliers")


def _cloud(frames: pa.Table, f: int, config: GeometricConfig):  # noqa: ANN202
    row = frames.slice(f, 1).to_pylist()[0]
    return make_cloud(load_depth(row), Camera.from_row(row), config)


def _error(frames: pa.Table, i: int, j: int, cam_i_from_cam_j: np.ndarray) -> tuple[float, float]:
    gt, _ = column_to_matrices(frames.column("gt_world_from_cam"))
    d = np.linalg.inv(np.linalg.inv(gt[i]) @ gt[j]) @ cam_i_from_cam_j
    angle = np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)))
    return float(angle), float(np.linalg.norm(d[:3, 3]))


def _none() -> np.ndarray:
    return np.zeros((0, 3))


def test_a_close_pair_is_registered_from_depth_alone(easy_frames: pa.Table) -> None:
    config = GeometricConfig()
    for i, j in ((3, 4), (8, 10)):
        reg, check = register_geometric(_cloud(easy_frames, i, config), _cloud(easy_frames, j, config), _rejected(i, j),
                                        _none(), _none(), RegistrationConfig(), config, np.random.default_rng(RNG_SEED))
        assert reg.accepted and reg.method == "geometric", check.reason
        angle, shift = _error(easy_frames, i, j, reg.cam_i_from_cam_j)
        assert angle < 1.0 and shift < 0.03, (i, j, angle, shift)
        assert 0 < reg.confidence <= config.confidence


def _plane_points(normal_axis: int, offset: float, extent: tuple[float, float], other: tuple[float, float],
                  step: float = 0.02) -> np.ndarray:
    u, v = np.meshgrid(np.arange(*extent, step), np.arange(*other, step))
    cols = [u.reshape(-1), v.reshape(-1)]
    cols.insert(normal_axis, np.full(u.size, offset))
    return np.stack(cols, axis=1)


def test_a_view_of_one_flat_wall_is_refused() -> None:
    config = GeometricConfig()
    wall = _plane_points(2, 2.0, (-1.0, 1.0), (-0.8, 0.8))  # z = 2 m in front of the camera
    cloud = cloud_from_points(wall, config)
    moved = cloud_from_points(wall + np.array([0.1, 0.0, 0.0]), config)  # slid along the wall
    reg, check = register_geometric(cloud, moved, _rejected(0, 1), _none(), _none(), RegistrationConfig(), config,
                                    np.random.default_rng(RNG_SEED))
    assert check.fitness > 0.9, "the wrong pose fits the wall perfectly: fitness alone would accept it"
    assert not reg.accepted and reg.method == "features" and "dominant plane" in reg.reason


def test_a_corridor_that_slides_along_its_axis_is_refused() -> None:
    config = GeometricConfig(min_off_plane_share=0.0)  # two walls and a floor: support off each plane exists
    corridor = np.concatenate([_plane_points(0, -1.0, (-0.5, 1.0), (1.0, 5.0)), _plane_points(0, 1.0, (-0.5, 1.0), (1.0, 5.0)),
                               _plane_points(1, 1.0, (-1.0, 1.0), (1.0, 5.0))])
    a = cloud_from_points(corridor, config)
    b = cloud_from_points(corridor + np.array([0.0, 0.0, 0.3]), config)  # 30 cm along the corridor
    reg, _ = register_geometric(a, b, _rejected(0, 1), _none(), _none(), RegistrationConfig(), config,
                                np.random.default_rng(RNG_SEED))
    assert not reg.accepted and "direction free" in reg.reason


def test_an_alignment_the_appearance_matches_contradict_is_refused(easy_frames: pa.Table) -> None:
    config = GeometricConfig()
    i, j = 3, 4
    ci, cj = _cloud(easy_frames, i, config), _cloud(easy_frames, j, config)
    wrong = np.eye(4)
    wrong[:3, 3] = [0.25, 0.0, 0.0]
    pts_j = cj.points[::50][:40]
    pts_i = pts_j @ wrong[:3, :3].T + wrong[:3, 3]  # 40 matches, all consistent with the wrong pose
    reg, check = register_geometric(ci, cj, _rejected(i, j, wrong, inliers=40), pts_i, pts_j, RegistrationConfig(),
                                    config, np.random.default_rng(RNG_SEED))
    assert not reg.accepted and "disagrees with the appearance matches" in reg.reason, check.reason


def test_blank_frames_are_registered_by_geometry(easy_sequence: Path, tmp_path: Path, monkeypatch) -> None:  # noqa: ANN001
    folder = shutil.copytree(easy_sequence, tmp_path / "blank")
    rgb = sorted((folder / "rgb").iterdir())
    for path in rgb[6:8]:  # lights out: no keypoint at all
        image = cv2.imread(str(path))
        cv2.imwrite(str(path), np.full_like(image, 128))
    frames = ingest(folder)
    rows = extract_sequence(frames, tmp_path / "store", FeatureConfig())
    from manifests import write_manifest, read_manifest

    features = read_manifest(write_manifest("features", rows, tmp_path / "features.parquet", {}), "features")
    assert [r["num_keypoints"] for r in rows][6:8] == [0, 0]
    without, _ = match_sequence(features, tmp_path / "m0.bin", 0, MatchStageConfig(geometric=GeometricConfig(enabled=False)))
    monkeypatch.setenv("SYNCPOSE_UNIT_CPUS", "2")  # the clouds made on two threads ...
    rows_g, stats = match_sequence(features, tmp_path / "m1.bin", 0, MatchStageConfig(), frames=frames)
    monkeypatch.setenv("SYNCPOSE_UNIT_CPUS", "1")  # ... give the records one thread gives
    assert match_sequence(features, tmp_path / "m2.bin", 0, MatchStageConfig(), frames=frames)[0] == rows_g
    blank = lambda r: r["i"] in (6, 7) or r["j"] in (6, 7)  # noqa: E731
    assert not any(r["accepted"] for r in without if blank(r))
    geometric = [r for r in rows_g if r["method"] == "geometric"]
    assert geometric and all(r["accepted"] and blank(r) and r["j"] - r["i"] <= 2 for r in geometric)
    assert stats["geometric_accepted"] == len(geometric)
    for frame in (6, 7):
        assert sum(r["i"] == frame or r["j"] == frame for r in geometric) >= 1
    for r in geometric:
        angle, shift = _error(frames, r["i"], r["j"], np.array(r["cam_i_from_cam_j"]).reshape(4, 4))
        assert angle < 1.0 and shift < 0.03, (r["i"], r["j"], angle, shift)


def test_voxel_downsampling_gives_the_mean_of_each_voxel_in_lexicographic_order() -> None:
    points = np.random.default_rng(RNG_SEED).uniform(-0.5, 0.5, size=(500, 3))
    voxel = 0.25
    keys = [tuple(k) for k in np.floor(points / voxel).astype(int)]
    expected = [np.mean([p for p, k in zip(points, keys) if k == key], axis=0) for key in sorted(set(keys))]
    np.testing.assert_allclose(_voxel_downsample(points, voxel), np.array(expected), atol=1e-12)
