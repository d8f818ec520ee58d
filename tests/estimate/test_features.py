"""Features: RootSIFT keypoints lifted with the depth map land on the scene; stores round-trip and refuse
truncation; the adaptive threshold keeps texture-poor frames usable; undistortion inverts OpenCV's model."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from manifests import column_to_matrices
from stages.common import InputError
from stages.common.feature_store import FeatureStore
from stages.common.rgbd import Camera, load_depth, sample_depth
from stages.features import FeatureConfig, detect_lifted, extract_sequence, rootsift
from stages.features.rootsift import _sift


def _store(rows: list[dict]) -> FeatureStore:
    return FeatureStore.open(Path(rows[0]["store"]), np.array([r["offset"] for r in rows]),
                             np.array([r["num_keypoints"] for r in rows]))


def test_lifted_keypoints_reproject_between_frames(easy_frames, tmp_path: Path) -> None:
    rows = extract_sequence(easy_frames.slice(0, 4), tmp_path / "store", FeatureConfig(min_keypoints=300))
    store = _store(rows)
    assert all(r["num_keypoints"] >= 300 for r in rows)
    gt, _ = column_to_matrices(easy_frames.column("gt_world_from_cam"))
    cam = Camera.from_row(easy_frames.slice(0, 1).to_pylist()[0])
    # Points of frame 0 moved into frame 3 by the true poses land where frame 3's depth says (same surface).
    pts = store.frame_points(0).astype(np.float64)
    rel = np.linalg.inv(gt[3]) @ gt[0]
    moved = pts @ rel[:3, :3].T + rel[:3, 3]
    uv = np.stack([cam.fx * moved[:, 0] / moved[:, 2] + cam.cx, cam.fy * moved[:, 1] / moved[:, 2] + cam.cy], 1)
    inside = (uv[:, 0] > 2) & (uv[:, 1] > 2) & (uv[:, 0] < cam.width - 3) & (uv[:, 1] < cam.height - 3)
    z = sample_depth(load_depth(easy_frames.slice(3, 1).to_pylist()[0]), uv[inside])
    ok = z > 0
    err = np.abs(z[ok] - moved[inside][ok, 2])
    assert ok.sum() > 200 and np.median(err) < 0.02
    d = store.frame_descriptors(0).astype(np.float32)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=2e-3)
    assert store.global_descriptors.shape[0] == 4


def test_adaptive_threshold_finds_keypoints_on_a_texture_poor_image() -> None:
    rng = np.random.default_rng(0)
    grey = np.full((240, 320), 128, np.uint8)
    grey = cv2.GaussianBlur((grey + rng.normal(0, 4, grey.shape)).clip(0, 255).astype(np.uint8), (0, 0), 2)
    depth = np.full((240, 320), 2.0, np.float32)
    cam = Camera(320, 240, 260.0, 260.0, 159.5, 119.5)
    fixed = FeatureConfig(min_keypoints=200, threshold_steps=0)
    adaptive = FeatureConfig(min_keypoints=200, threshold_steps=4)
    n_fixed = len(detect_lifted(grey, depth, cam, fixed)[0])
    kp, pts, desc, _, thr = detect_lifted(grey, depth, cam, adaptive)
    assert len(kp) > n_fixed and thr < adaptive.contrast_threshold
    np.testing.assert_allclose(pts[:, 2], 2.0, atol=1e-6)


def _texture_poor(noise: float = 4.0) -> np.ndarray:
    rng = np.random.default_rng(0)
    grey = np.full((240, 320), 128, np.uint8)
    return cv2.GaussianBlur((grey + rng.normal(0, noise, grey.shape)).clip(0, 255).astype(np.uint8), (0, 0), 2)


@pytest.mark.parametrize("threshold, noise", [(0.02, 32.0), (0.01, 16.0), (0.005, 8.0)])
def test_a_lower_threshold_run_holds_the_higher_thresholds_detections(threshold: float, noise: float) -> None:
    cv2.setNumThreads(1)
    config = FeatureConfig()
    grey = _texture_poor(noise)
    direct = _sift(grey, threshold, config)
    derived = _sift(grey, threshold / 2, config).at_threshold(threshold)
    assert 20 < len(direct.order) < len(_sift(grey, threshold / 2, config).order)
    np.testing.assert_array_equal(derived.pixels[derived.order], direct.pixels[direct.order])
    np.testing.assert_array_equal(derived.descriptors[derived.order], direct.descriptors[direct.order])


def test_climbing_threshold_costs_one_sift_run_and_finds_the_same(monkeypatch) -> None:
    import sys

    module = sys.modules["stages.features.rootsift"]  # the package re-exports a function of the same name

    grey, depth = _texture_poor(), np.full((240, 320), 2.0, np.float32)
    cam = Camera(320, 240, 260.0, 260.0, 159.5, 119.5)
    config = FeatureConfig(min_keypoints=150)
    runs: list[float] = []
    real = module._sift

    def counted(image, threshold, conf):
        runs.append(threshold)
        return real(image, threshold, conf)

    monkeypatch.setattr(module, "_sift", counted)
    stepwise = [detect_lifted(grey, depth, cam, config, start_threshold=0.01)]  # runs 0.01, then lower as needed
    first = list(runs)
    runs.clear()
    climbing = detect_lifted(grey, depth, cam, config, start_threshold=2 * stepwise[0][4])
    assert runs == [stepwise[0][4]] and first[-1] == stepwise[0][4] and len(first) >= 2
    for a, b in zip(climbing, stepwise[0]):
        np.testing.assert_array_equal(a, b)


def test_rootsift_is_unit_norm() -> None:
    d = np.abs(np.random.default_rng(1).normal(size=(10, 128))).astype(np.float32)
    np.testing.assert_allclose(np.linalg.norm(rootsift(d), axis=1), 1.0, atol=1e-5)


def test_undistortion_inverts_the_plumb_bob_model() -> None:
    cam = Camera(640, 480, 517.3, 516.5, 318.6, 255.3, (0.262383, -0.953104, -0.005358, 0.002628, 1.163314))
    ideal = np.array([[100.0, 80.0], [320.0, 240.0], [600.0, 400.0]])
    rays = np.concatenate([(ideal - [cam.cx, cam.cy]) / [cam.fx, cam.fy], np.ones((3, 1))], axis=1)
    distorted, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), cam.matrix, np.array(cam.distortion))
    np.testing.assert_allclose(cam.undistort_pixels(distorted.reshape(-1, 2)), ideal, atol=0.05)


def test_a_truncated_store_is_refused(easy_frames, tmp_path: Path) -> None:
    rows = extract_sequence(easy_frames.slice(0, 2), tmp_path / "store", FeatureConfig())
    path = tmp_path / "store" / "descriptors.f16"
    path.write_bytes(path.read_bytes()[:-10])
    with pytest.raises(InputError, match="truncated or corrupt"):
        _store(rows)


def test_a_frame_without_valid_depth_gets_no_keypoints(easy_frames, tmp_path: Path) -> None:
    row = easy_frames.slice(0, 1).to_pylist()[0]
    empty = tmp_path / "zero_depth.png"
    cv2.imwrite(str(empty), np.zeros((240, 320), np.uint16))
    table = easy_frames.slice(0, 1).set_column(easy_frames.schema.get_field_index("depth_path"), "depth_path",
                                                [[str(empty)]])
    out = extract_sequence(table, tmp_path / "store", FeatureConfig())
    assert out[0]["num_keypoints"] == 0 and out[0]["num_detected"] > 0 and row["index"] == 0


def _step_depth() -> np.ndarray:
    """[60 x 80] a slanted background (2.0 m rising to 2.4 m left to right) with a box at 1.2 m in columns 40+."""
    depth = np.tile(np.linspace(2.0, 2.4, 80, dtype=np.float32), (60, 1))
    depth[:, 40:] = 1.2
    return depth


def test_depth_edges_mark_steps_and_holes_not_slopes() -> None:
    from stages.common.rgbd import depth_edges

    depth = _step_depth()
    depth[10, 10] = 0.0
    edges = depth_edges(depth)
    assert edges[:, 39:41].all() and not edges[:, 42:].any()  # both sides of the step, nothing on the box
    assert edges[10, 10] and edges[9, 10] and edges[10, 11]  # the hole and its neighbours
    assert edges[30:, :38].sum() == 0  # the slope (0.5% a pixel) has none


def test_edge_radius_leaves_out_keypoints_near_an_occluding_contour() -> None:
    depth = _step_depth()
    pixels = np.array([[x, 30.0] for x in range(30, 50)])
    near3 = sample_depth(depth, pixels, edge_radius=3) == 0
    near1 = sample_depth(depth, pixels, edge_radius=1) == 0
    columns = pixels[:, 0]
    # the edge pixels are columns 39 and 40: radius 3 leaves out 36-43, the 3x3 test those two
    np.testing.assert_array_equal(columns[near3], np.arange(36, 44))
    np.testing.assert_array_equal(columns[near1], np.arange(39, 41))
    # far from the step, on the slope, the depth is the pixel's own with either radius
    far = (columns < 36) | (columns > 43)
    np.testing.assert_array_equal(sample_depth(depth, pixels, edge_radius=3)[far], depth[30, columns[far].astype(int)])


def test_edge_radius_setting_is_validated_and_reaches_the_keypoints(easy_frames) -> None:
    from stages.common.rgbd import depth_edges

    with pytest.raises(ValueError, match="edge_radius_px"):
        FeatureConfig(edge_radius_px=0)
    row = easy_frames.slice(0, 1).to_pylist()[0]
    grey, depth = cv2.imread(row["rgb_path"], cv2.IMREAD_GRAYSCALE), load_depth(row)
    cam = Camera.from_row(row)
    edges = cv2.dilate(depth_edges(depth).astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    counts = {}
    for radius in (1, 3):
        kp = detect_lifted(grey, depth, cam, FeatureConfig(min_keypoints=300, edge_radius_px=radius))[0]
        on_edge = edges[np.rint(kp[:, 1]).astype(int), np.rint(kp[:, 0]).astype(int)]
        counts[radius] = (len(kp), int(on_edge.sum()))
    assert counts[1][1] > 0 and counts[3][1] == 0  # the scene has contours; radius 3 keeps none near them
    assert counts[3][0] >= 300


def _mirror_shift(config: FeatureConfig) -> float:
    """Half the median x difference between SIFT detections on an image and (mirrored back) on its mirror: a
    detector whose positions are unbiased gives 0."""
    from scipy.spatial import cKDTree

    grey = _texture_poor(32.0)
    width = grey.shape[1]
    found = _sift(grey, 0.01, config).pixels
    mirrored = _sift(np.ascontiguousarray(grey[:, ::-1]), 0.01, config).pixels
    back = np.c_[width - 1 - mirrored[:, 0], mirrored[:, 1]]
    dist, index = cKDTree(back).query(found)
    near = dist < 0.8
    assert near.sum() > 100
    return float(np.median(found[near, 0] - back[index[near], 0]) / 2)


def test_precise_upscale_removes_opencvs_quarter_pixel_shift() -> None:
    cv2.setNumThreads(1)
    assert abs(_mirror_shift(FeatureConfig(precise_upscale=True))) < 0.02
    assert _mirror_shift(FeatureConfig()) > 0.2  # OpenCV's default doubling: +0.25 px
