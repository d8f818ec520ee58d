"""The dense + sparse joint refinement with self-calibration (stages.refine.joint) on a synthetic RGB-D room
with known poses (tests/refine/dense_scene.py), and the ground-truth-free choice between candidates."""

from __future__ import annotations

import dataclasses

import numpy as np
import pyarrow as pa
import pytest
from scipy.spatial.transform import Rotation

from manifests import read_manifest
from manifests.io import write_manifest
from stages.refine.joint import (
    Calibration,
    JointConfig,
    _invert,
    _Window,
    body_velocity,
    dense_frame,
    depth_trajectory,
    joint_adjust,
    select_dense_edges,
)
from stages.refine.refine import RefineConfig, choose_joint

from .dense_scene import make_dense_scene
from .test_bundle import perturb, pose_errors

OFFSET = np.eye(4)  # a misregistered depth camera: 3.5 cm and about 1 deg from the colour camera
OFFSET[:3, :3] = Rotation.from_rotvec(np.radians([0.6, -0.5, 0.7])).as_matrix()
OFFSET[:3, 3] = [0.03, -0.015, 0.01]
LOOSE = dict(calibration_sigma_deg=5.0, calibration_sigma_m=0.1)  # priors that leave the data in charge


def run(scene, initial, config: JointConfig):
    frames = [dense_frame(d, k, config) for d, k in zip(scene.depth_maps, scene.intrinsics)]
    return joint_adjust(initial, scene.intrinsics, scene.tracks, scene.pixels, scene.depths, lambda f: frames[f],
                        scene.edges(), scene.timestamps, None, None, config)


def small_config(**changes) -> JointConfig:
    return dataclasses.replace(JointConfig(depth_decimation=1), **changes)


def _window(scene, config, calibration=Calibration()):
    n = len(scene.world_from_cam)
    frames = [dense_frame(d, k, config) for d, k in zip(scene.depth_maps, scene.intrinsics)]
    edges = select_dense_edges(scene.edges(), config.max_edges_per_frame)
    empty = (np.zeros(0, int), np.zeros(0, int), np.zeros((0, 2)), np.zeros(0), np.zeros((0, 4)))
    return _Window(_invert(scene.world_from_cam), np.ones(n, bool), empty, np.zeros((0, 3)),
                   np.concatenate([edges, edges[:, ::-1]]), frames, np.zeros((n, 6)), np.zeros(n), calibration,
                   (np.zeros(8), np.eye(8)), config)


def test_dense_model_matches_the_sensor_and_its_jacobians_are_right() -> None:
    scene = make_dense_scene(8, colour_from_depth=OFFSET)
    config = small_config()
    window = _window(scene, config)
    C = _invert(scene.world_from_cam)
    truth = Calibration(OFFSET)
    assoc = window.associate(C, truth)
    # the true offset explains the depth (but near creases, where the smoothed normals bend)
    at_truth = np.abs(window.dense_residuals(C, truth, assoc, False))
    wrong = window.associate(C, Calibration())
    at_identity = np.abs(window.dense_residuals(C, Calibration(), wrong, False))
    assert np.median(at_truth) < 1e-4  # float32 depth maps
    # ... and no offset does not (between close frames only weakly: the depth cameras move almost alike)
    assert at_truth.mean() < 0.2 * at_identity.mean(), (at_truth.mean(), at_identity.mean())
    rng = np.random.default_rng(0)
    step = rng.normal(0.0, 1e-7, (8, 6))
    res, J_i, J_j = window.dense_residuals(C, truth, assoc, True)
    moved, _, _ = window.apply(step.ravel(), np.zeros((0, 3)), np.zeros(8))
    predicted = res + np.einsum("ri,ri->r", J_i, step[assoc["i"]]) + np.einsum("ri,ri->r", J_j, step[assoc["j"]])
    actual = window.dense_residuals(moved, truth, assoc, False)
    assert np.abs(actual - predicted).max() < 1e-3 * np.abs(actual - res).max()


def test_recovers_poses_noise_free() -> None:
    scene = make_dense_scene(16)
    initial = perturb(scene.world_from_cam, 1, deg=(0.3, 0.6), cm=(0.5, 1.5))
    result = run(scene, initial, small_config(estimate_offset=False, estimate_time_offset=False))
    rot, trans = pose_errors(result.world_from_cam, scene.world_from_cam)
    rot0, trans0 = pose_errors(initial, scene.world_from_cam)
    # noise-free up to the nearest-pixel depth look-ups (keypoint depth and the projective association)
    assert rot.max() < 0.1 and trans.max() < 0.0075, (rot.max(), trans.max())
    assert trans.mean() < 0.25 * trans0.mean() and rot.mean() < 0.2 * rot0.mean()


def test_recovers_poses_with_noise_better_than_without_the_dense_terms() -> None:
    # pixel noise 0.2 px at f = 130 px (about 1 px at 640 x 480), Kinect-like depth noise 1.5 mm * z^2
    scene = make_dense_scene(16, seed=3, pixel_noise=0.2, depth_noise=0.001, fps=10.0, num_points=1200)
    initial = perturb(scene.world_from_cam, 2, deg=(0.3, 0.6), cm=(0.5, 1.5))
    config = small_config(estimate_offset=False, estimate_time_offset=False, max_iterations=8)
    result = run(scene, initial, config)
    sparse_only = run(scene, initial, dataclasses.replace(config, dense_weight=0.0))
    rot, trans = pose_errors(result.world_from_cam, scene.world_from_cam)
    rot0, trans0 = pose_errors(initial, scene.world_from_cam)
    rot_s, trans_s = pose_errors(sparse_only.world_from_cam, scene.world_from_cam)
    assert rot.mean() < 0.5 * rot0.mean() and trans.mean() < 0.8 * trans0.mean(), (rot.mean(), trans.mean())
    assert trans.mean() < trans_s.mean() and rot.mean() < rot_s.mean(), (trans.mean(), trans_s.mean(), rot.mean(),
                                                                         rot_s.mean())


def test_no_calibration_error_stays_near_zero() -> None:
    scene = make_dense_scene(12, seed=4, pixel_noise=0.1, fps=8.0)
    initial = perturb(scene.world_from_cam, 3, deg=(0.1, 0.2), cm=(0.2, 0.5))
    result = run(scene, initial, small_config(dense_samples=150, max_iterations=20, estimate_offset=True))
    calib = result.calibration
    assert calib.offset_m() < 0.005 and calib.offset_deg() < 0.25, (calib.offset_m(), calib.offset_deg())
    assert abs(calib.time_offset_s) < 0.003
    assert calib.depth_scale == 1.0  # not estimated by default (unobservable)


def test_recovers_a_colour_depth_offset() -> None:
    # 8 frames/s: 1.5 s of hand-held wobble, enough rotation about different axes to see the offset
    scene = make_dense_scene(16, colour_from_depth=OFFSET, fps=8.0)
    initial = perturb(scene.world_from_cam, 4, deg=(0.1, 0.2), cm=(0.2, 0.5))
    result = run(scene, initial, small_config(dense_samples=150, max_iterations=20, estimate_offset=True, **LOOSE))
    est = result.calibration.colour_from_depth
    assert np.linalg.norm(est[:3, 3] - OFFSET[:3, 3]) < 0.2 * np.linalg.norm(OFFSET[:3, 3]), est[:3, 3]
    angle_error = Rotation.from_matrix(est[:3, :3] @ OFFSET[:3, :3].T).magnitude()
    assert angle_error < 0.2 * Rotation.from_matrix(OFFSET[:3, :3]).magnitude(), np.degrees(angle_error)
    rot, trans = pose_errors(result.world_from_cam, scene.world_from_cam)
    rot0, trans0 = pose_errors(initial, scene.world_from_cam)
    assert trans.mean() < trans0.mean() and rot.mean() < rot0.mean()


def test_recovers_a_time_offset() -> None:
    scene = make_dense_scene(16, time_offset_s=0.025)
    initial = perturb(scene.world_from_cam, 5, deg=(0.1, 0.2), cm=(0.2, 0.5))
    result = run(scene, initial, small_config(estimate_offset=False, max_iterations=20, dense_samples=150))
    assert abs(result.calibration.time_offset_s - 0.025) < 0.2 * 0.025, result.calibration.time_offset_s


def test_depth_trajectory_and_velocity() -> None:
    scene = make_dense_scene(6)
    v = body_velocity(scene.world_from_cam, scene.timestamps)
    # moving each colour pose by its velocity for one frame lands near the next pose
    ahead = depth_trajectory(scene.world_from_cam, scene.timestamps, scene.timestamps + 1.0 / 30, Calibration())
    assert np.abs(ahead[2:4, :3, 3] - scene.world_from_cam[3:5, :3, 3]).max() < 2e-3
    assert v.shape == (6, 6)
    moved = depth_trajectory(scene.world_from_cam, scene.timestamps, None, Calibration(OFFSET))
    np.testing.assert_allclose(moved, scene.world_from_cam @ OFFSET)


def test_dense_edges_are_bounded_per_frame() -> None:
    edges = np.array([(i, j) for i in range(30) for j in range(i + 1, 30)])  # all pairs offered
    chosen = select_dense_edges(edges, 4)
    assert np.bincount(chosen.ravel(), minlength=30).max() <= 4
    assert len(chosen) <= 2 * 30
    assert {(i, i + 1) for i in range(29)} <= {tuple(e) for e in chosen}  # nearest in time first


def test_choice_keeps_the_better_candidate_and_says_why() -> None:
    config = RefineConfig()
    rng = np.random.default_rng(0)
    kept = 0.02 + 0.002 * rng.random(40)
    keep, why = choose_joint(1.0, 1.01, kept * 0.8, kept, config)
    assert keep and "depth residual" in why
    keep, why = choose_joint(1.0, 1.01, kept * 1.05, kept, config)  # depth residual higher: not kept
    assert not keep
    keep, why = choose_joint(1.0, 1.3, kept * 0.5, kept, config)  # depth better but the depth-free check worse
    assert not keep and "depth-free" in why
    keep, _ = choose_joint(1.0, 1.0, kept * 0.97, kept, config)  # consistent, but below joint_min_gain
    assert not keep
    noisy = kept * 0.9 + 0.02 * np.tile([1.0, -1.0], 20)  # a 10% mean drop not consistent over the pairs
    keep, why = choose_joint(1.0, 1.0, noisy, kept, config)
    assert not keep and "(t " in why


def test_quality_files_without_the_calibration_columns_still_read(tmp_path) -> None:
    from manifests.schemas import QUALITY

    row = {f.name: None for f in QUALITY}
    row.update(sequence="s", method="rootsift", **{"pass": 0}, num_frames=2, min_pairs=1, share_with_min_pairs=1.0,
               loops_proposed=0, loops_accepted=0, loops_rejected=0, pairs_dropped_by_sync=0, components=1,
               frames_interpolated=0, likely_failed=False)
    path = write_manifest("quality", [row], tmp_path / "q.parquet", {})
    old = read_manifest(path, "quality").drop_columns(
        ["refinement_reason", "calib_offset_m", "calib_offset_deg", "calib_colour_from_depth", "calib_depth_scale",
         "calib_time_offset_s"])
    import pyarrow.parquet as pq

    pq.write_table(old.replace_schema_metadata(pq.read_table(path).schema.metadata), tmp_path / "old.parquet")
    table = read_manifest(tmp_path / "old.parquet", "quality")
    assert table.column("calib_offset_m").to_pylist() == [None]
    assert isinstance(table, pa.Table)


def test_bad_edges_are_refused() -> None:
    scene = make_dense_scene(4)
    with pytest.raises(ValueError, match="edges reference frames"):
        joint_adjust(scene.world_from_cam, scene.intrinsics, scene.tracks, scene.pixels, scene.depths,
                     lambda f: None, np.array([[0, 9]]), scene.timestamps)
