"""The keypoints' shared per-frame error (stages.refine.shared_error, bundle.frame_weights) and the dense odometry's
timing (stages.refine.factor_timing), on synthetic scenes with known poses."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stages.refine import BundleConfig, bundle_adjust
from stages.refine.bundle import frame_weights
from stages.refine.config import OdometryConfig, RefineConfig
from stages.refine.factor_timing import estimate_time_offset, rotation_disagreement, time_aligned
from stages.refine.joint import Calibration, depth_trajectory
from stages.refine.pose_factors import PoseFactors
from stages.refine.refine import RefineOutcome, _shared_error_candidate
from stages.refine.shared_error import rotation_closure, shared_keypoint_error

from .test_bundle import INTRINSICS, make_scene, perturb, pose_errors
from .test_pose_factors import _relative_factors


def test_frame_weights_give_a_frame_the_information_of_its_shared_error() -> None:
    frames = np.array([0, 0, 0, 0, 1])
    np.testing.assert_array_equal(frame_weights(frames, 2, 0.3, 0.0), np.ones(5))
    w = frame_weights(frames, 2, 0.3, 0.6)
    # n observations of sigma s, each weighted 1 / (1 + n f^2 / s^2): together 1 / (s^2 / n + f^2)
    assert np.isclose(w[:4].sum() / 0.3**2, 1.0 / (0.3**2 / 4 + 0.6**2))
    assert np.isclose(w[4] / 0.3**2, 1.0 / (0.3**2 + 0.6**2))
    with pytest.raises(ValueError, match="frame_sigma_px"):
        BundleConfig(frame_sigma_px=-1.0)
    with pytest.raises(ValueError, match="lm"):
        scene = make_scene(n=4, num_points=200)
        bundle_adjust(scene.world_from_cam, scene.intrinsics, scene.tracks, scene.pixels, scene.depths,
                      config=BundleConfig(solver="scipy", frame_sigma_px=0.5))


def _shift_frames(scene, pixels: float, seed: int) -> None:  # noqa: ANN001
    """Move every keypoint of each frame (but frame 0) by one shared shift of ``pixels`` in a random direction."""
    rng = np.random.default_rng(seed)
    for f in range(1, len(scene.world_from_cam)):
        angle = rng.uniform(0, 2 * np.pi)
        scene.uv[scene.offsets[f]:scene.offsets[f + 1]] += pixels * np.array([np.cos(angle), np.sin(angle)])


def test_with_the_shared_error_modelled_accurate_odometry_sets_the_frame_to_frame_rotation() -> None:
    scene = make_scene(n=20, num_points=1500, seed=4, pixel_noise=0.3)
    _shift_frames(scene, 2.0, seed=1)  # 2 px at f = 525: 0.22 deg of rotation per frame, shared by all keypoints
    initial = perturb(scene.world_from_cam, seed=2, deg=(0.3, 0.6), cm=(0.5, 1.0))
    factors = PoseFactors(*(np.concatenate(x) for x in zip(*(
        (f.a, f.b, f.cam_b_from_cam_a, f.information)
        for f in (_relative_factors(scene.world_from_cam, 0.01, 0.0005, np.random.default_rng(g), gap=g)
                  for g in (1, 2))))))
    rotation = {}
    for shared in (0.0, 2.0):
        config = BundleConfig(max_iterations=20, pixel_sigma=0.3, frame_sigma_px=shared)
        result = bundle_adjust(initial, scene.intrinsics, scene.tracks, scene.pixels, scene.depths, config=config,
                               pose_factors=factors)
        rotation[shared] = pose_errors(result.world_from_cam, scene.world_from_cam)[0].mean()
    # independent keypoints: each frame follows its shifted keypoints (measured 0.076 deg); modelled: 0.019
    assert rotation[0.0] > 0.05 and rotation[2.0] < 0.35 * rotation[0.0], rotation


def _chain_poses(n: int) -> np.ndarray:
    out = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        out[i, :3, :3] = Rotation.from_rotvec([0.0, np.radians(2.0 * i), 0.0]).as_matrix()
        out[i, :3, 3] = [0.02 * i, 0.0, 0.0]
    return out


def _with_frame_rotation_errors(world_from_cam: np.ndarray, deg: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = world_from_cam.copy()
    for i in range(len(out)):
        axis = rng.normal(size=3)
        out[i, :3, :3] = out[i, :3, :3] @ Rotation.from_rotvec(np.radians(deg) * axis / np.linalg.norm(axis)).as_matrix()
    return out


def _gap_factors(world_from_cam: np.ndarray, sigma_deg: float, seed: int, group: int = 0) -> PoseFactors:
    parts = [_relative_factors(world_from_cam, sigma_deg, 0.0005, np.random.default_rng(seed + g), gap=g) for g in (1, 2)]
    a = np.concatenate([p.a for p in parts])
    return PoseFactors(a, np.concatenate([p.b for p in parts]), np.concatenate([p.cam_b_from_cam_a for p in parts]),
                       np.concatenate([p.information for p in parts]), group=np.full(len(a), group))


def test_the_shared_error_is_found_from_the_odometry_and_its_closure() -> None:
    truth = _chain_poses(40)
    factors = _gap_factors(truth, 0.01, seed=0)
    closure, triangles = rotation_closure(factors)
    assert triangles == 38 and 0.005 < np.degrees(closure) < 0.04
    assert shared_keypoint_error(factors, truth, 525.0, 2.0)[0] is None  # poses that agree with the odometry
    poses = _with_frame_rotation_errors(truth, 0.2, seed=3)
    shared_px, why = shared_keypoint_error(factors, poses, 525.0, 2.0)
    assert shared_px is not None and "closure" in why
    assert 0.14 < np.degrees(shared_px / 525.0) < 0.26, shared_px  # each frame's keypoints off by 0.2 deg
    # triangles are closed within one measurement set: a second, offset set adds its own triangles, not mixed ones
    other = _gap_factors(truth, 0.01, seed=10, group=1)
    both = PoseFactors(np.concatenate([factors.a, other.a]), np.concatenate([factors.b, other.b]),
                       np.concatenate([factors.cam_b_from_cam_a, other.cam_b_from_cam_a]),
                       np.concatenate([factors.information, other.information]),
                       group=np.concatenate([factors.group, other.group]))
    assert rotation_closure(both)[1] == 76


def _jerky_poses(timestamps: np.ndarray) -> np.ndarray:
    """world_from_cam at any time: a hand-held shake (several frequencies) on a slow pan."""
    out = np.tile(np.eye(4), (len(timestamps), 1, 1))
    for k, t in enumerate(timestamps):
        rotvec = np.radians([8 * np.sin(9 * t) + 3 * np.sin(23 * t), 20 * t + 6 * np.sin(13 * t), 4 * np.sin(17 * t)])
        out[k, :3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
        out[k, :3, 3] = [0.3 * t + 0.02 * np.sin(11 * t), 0.01 * np.sin(7 * t), 0.0]
    return out


def _depth_factors(timestamps: np.ndarray, offset_s: float) -> PoseFactors:
    """Exact odometry between the depth cameras, taken offset_s after the colour images, gaps 1 and 2."""
    depth = np.linalg.inv(_jerky_poses(timestamps + offset_s))  # depth cam_from_world
    world = np.linalg.inv(depth)
    a = np.concatenate([np.arange(len(timestamps) - g) for g in (1, 2)])
    b = a + np.concatenate([np.full(len(timestamps) - g, g) for g in (1, 2)])
    return PoseFactors(a, b, depth[b] @ world[a], np.tile(np.eye(6) * 1e6, (len(a), 1, 1)))


@pytest.mark.parametrize("offset_ms", [0.0, 12.0, -20.0])
def test_the_depth_images_time_offset_is_found_and_removed(offset_ms: float) -> None:
    timestamps = np.arange(60) / 30.0
    colour = _jerky_poses(timestamps)
    factors = _depth_factors(timestamps, offset_ms / 1000)
    config = OdometryConfig()
    tau = estimate_time_offset(factors, colour, timestamps, timestamps, config)
    assert abs(tau * 1000 - offset_ms) <= 3.0, tau
    moved = time_aligned(factors, colour, timestamps, timestamps, tau)
    before, after = rotation_disagreement(factors, colour), rotation_disagreement(moved, colour)
    if offset_ms:
        assert after < 0.5 * before, (before, after)
    # a known difference of the timestamps is the same offset, not found again
    assert abs(estimate_time_offset(factors, colour, timestamps, timestamps + offset_ms / 1000, config)) <= 0.003
    np.testing.assert_allclose(depth_trajectory(colour, timestamps, None, Calibration())[:, :3, :3], colour[:, :3, :3])


def test_the_shared_error_is_not_tested_where_depth_and_colour_were_taken_apart() -> None:
    timestamps = np.arange(30) / 30.0
    poses = _with_frame_rotation_errors(_chain_poses(30), 0.3, seed=1)
    kept = RefineOutcome(poses, "bundle", None, None, None, "kept")
    factors = _gap_factors(_chain_poses(30), 0.01, seed=0)
    frames = [{"timestamp": float(t), "depth_timestamp": float(t) + 0.01} for t in timestamps]
    out = _shared_error_candidate(kept, poses, timestamps, timestamps + 0.01, np.tile(INTRINSICS, (30, 1)),
                                  np.ones(30, bool), None, None, None, None, frames, factors, 0.0, RefineConfig())
    assert out is kept  # 10 ms apart: the odometry's disagreement is not laid on the keypoints
