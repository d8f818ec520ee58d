"""The rolling shutter in the bundle adjustment: pixels of a turning camera, each row seen at its own time."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stages.refine import BundleConfig, bundle_adjust
from stages.refine.joint import body_velocity
from stages.refine.rolling_shutter import RollingShutter, shutter_points
from tests.refine.test_bundle import (HEIGHT, INTRINSICS, WIDTH, Scene, perturb, pose_errors, room_points,
                                      tracks_from_views)

FPS = 30.0


def hand_held(t: np.ndarray) -> np.ndarray:
    """[len(t) x 4 x 4] world_from_cam at times t (s): a pan of 30 deg/s with a 1.5 Hz nod of 5 deg and a roll,
    walking 0.3 m/s: up to about 80 deg/s, as a hand-held camera turns."""
    angles = np.stack([np.radians(30.0) * t, np.radians(5.0) * np.sin(2 * np.pi * 1.5 * t),
                       np.radians(3.0) * np.sin(2 * np.pi * 0.9 * t)], 1)
    poses = np.tile(np.eye(4), (len(t), 1, 1))
    poses[:, :3, :3] = Rotation.from_euler("YXZ", angles).as_matrix()
    poses[:, :3, 3] = np.stack([0.3 * t, 0.05 * np.sin(3 * t), 0.1 * t], 1)
    return poses


def rolling_shutter_scene(n: int, readout_s: float, seed: int = 0, pixel_noise: float = 0.3) -> Scene:
    """Pixels where each point was seen by the row that saw it: the row's time depends on the row, found by
    fixed-point iteration (it converges in a few steps: the image moves by pixels within a frame)."""
    rng = np.random.default_rng(seed)
    points = room_points(6000, rng)
    times = np.arange(n) / FPS
    gt = hand_held(times)
    fx, fy, cx, cy = INTRINSICS
    uvs, zs, ids = [], [], []
    for f in range(n):
        s = np.zeros(len(points))
        for _ in range(5):
            pose = hand_held(times[f] + s)
            cam = np.einsum("pji,pj->pi", pose[:, :3, :3], points - pose[:, :3, 3])
            z = cam[:, 2]
            safe = np.where(z > 0.3, z, 1.0)
            u, v = fx * cam[:, 0] / safe + cx, fy * cam[:, 1] / safe + cy
            s = (np.clip(v, 0, HEIGHT - 1) / (HEIGHT - 1) - 0.5) * readout_s
        idx = np.flatnonzero((z > 0.3) & (z < 6.0) & (u > -0.5) & (u < WIDTH - 0.5) & (v > -0.5) & (v < HEIGHT - 0.5))
        uvs.append(np.stack([u[idx], v[idx]], 1) + rng.normal(0.0, pixel_noise, (len(idx), 2)))
        mid = (points[idx] - gt[f, :3, 3]) @ gt[f, :3, :3]  # the depth camera: a global shutter at the timestamp
        zs.append(mid[:, 2] + (0.002 + 0.002 * mid[:, 2] ** 2) * rng.normal(size=len(idx)))
        ids.append(idx)
    tracks, offsets = tracks_from_views(ids)
    return Scene(gt, np.tile(INTRINSICS, (n, 1)), tracks, np.concatenate(uvs), np.concatenate(zs), offsets)


def _adjust(scene: Scene, initial: np.ndarray, shutter: RollingShutter | None):
    config = BundleConfig(window=40, overlap=10, pixel_sigma=0.3, loss="cauchy", loss_scale=1.0, max_iterations=15)
    return bundle_adjust(initial, scene.intrinsics, scene.tracks, scene.pixels, scene.depths, config=config,
                         shutter=shutter)


def _shutter(initial: np.ndarray, n: int, **kw) -> RollingShutter:
    return RollingShutter(body_velocity(initial, np.arange(n) / FPS), np.full(n, HEIGHT - 1.0), timestamps=np.arange(n) / FPS, **kw)


def test_shutter_points_match_the_pose_at_the_row_time() -> None:
    t = np.array([0.4])
    world_from_cam = hand_held(t)
    velocity = body_velocity(hand_held(t + np.array([[-1e-3], [1e-3]]).ravel()).reshape(2, 4, 4), t[0] + np.array(
        [-1e-3, 1e-3]))[:1]
    p = np.array([[0.3, -0.2, 2.0]])
    world = world_from_cam[0, :3, :3] @ p[0] + world_from_cam[0, :3, 3]
    later = hand_held(t + 0.01)[0]
    expected = later[:3, :3].T @ (world - later[:3, 3])
    # phase 0.5 (the bottom row) with a 20 ms readout: seen 10 ms after the timestamp
    p_s, d = shutter_points(p, velocity, np.array([0.5]), 0.02)
    # constant velocity, to first order: within a few percent of the motion over the 10 ms
    assert np.linalg.norm(p_s[0] - expected) < 0.05 * np.linalg.norm(p[0] - expected)
    eps = 1e-6
    numeric = (shutter_points(p + [eps, 0, 0], velocity, np.array([0.5]), 0.02)[0] - p_s) / eps
    assert np.allclose(numeric[0], d[0][:, 0], atol=1e-6)


def test_bundle_adjustment_estimates_the_readout_and_undoes_the_skew() -> None:
    n, readout = 40, 0.03
    scene = rolling_shutter_scene(n, readout)
    initial = perturb(scene.world_from_cam, seed=1, deg=(0.2, 0.4), cm=(0.5, 1.0))
    plain = _adjust(scene, initial, None)
    modelled = _adjust(scene, initial, _shutter(initial, n))
    assert plain.readout_s is None
    assert modelled.readout_s == pytest.approx(readout, rel=0.15)
    rot_plain, pos_plain = pose_errors(plain.world_from_cam, scene.world_from_cam)
    rot_rs, pos_rs = pose_errors(modelled.world_from_cam, scene.world_from_cam)
    assert np.mean(rot_rs) < 0.5 * np.mean(rot_plain)
    assert np.mean(pos_rs) < 0.7 * np.mean(pos_plain)


def test_a_global_shutter_gets_a_readout_near_zero() -> None:
    n = 40
    scene = rolling_shutter_scene(n, 0.0, seed=2)
    initial = perturb(scene.world_from_cam, seed=3, deg=(0.2, 0.4), cm=(0.5, 1.0))
    plain = _adjust(scene, initial, None)
    modelled = _adjust(scene, initial, _shutter(initial, n))
    assert modelled.readout_s < 0.003
    rot_plain, _ = pose_errors(plain.world_from_cam, scene.world_from_cam)
    rot_rs, _ = pose_errors(modelled.world_from_cam, scene.world_from_cam)
    assert np.mean(rot_rs) < 1.1 * np.mean(rot_plain)


def test_bad_shutter_inputs_raise() -> None:
    with pytest.raises(ValueError, match="velocity must be"):
        RollingShutter(np.zeros((3, 5)), np.ones(3))
    with pytest.raises(ValueError, match="row spans"):
        RollingShutter(np.zeros((3, 6)), np.zeros(3))
    with pytest.raises(ValueError, match="readout"):
        RollingShutter(np.zeros((3, 6)), np.ones(3), readout_s=0.2)


def test_held_aside_scores_see_the_rows_own_cameras() -> None:
    """The held-aside checks with the shutter score a rolling-shutter trajectory by the pixels' own rows: on the
    true poses they then fit the pixels better than without it."""
    from stages.refine.holdout import holdout_error, holdout_triangulation_error

    n, readout = 30, 0.03
    scene = rolling_shutter_scene(n, readout, seed=4)
    truth = scene.world_from_cam
    seen = _shutter(truth, n, readout_s=readout, estimate=False)
    plain = holdout_triangulation_error(truth, scene.intrinsics, scene.tracks, scene.pixels)
    modelled = holdout_triangulation_error(truth, scene.intrinsics, scene.tracks, scene.pixels, shutter=seen)
    assert modelled < 0.7 * plain
    lifted_plain = holdout_error(truth, scene.intrinsics, scene.tracks, scene.pixels, scene.depths)
    lifted = holdout_error(truth, scene.intrinsics, scene.tracks, scene.pixels, scene.depths, shutter=seen)
    assert lifted < lifted_plain


def test_observation_cameras_agree_with_shutter_points() -> None:
    from stages.refine.rolling_shutter import observation_cameras

    n = 5
    poses = hand_held(np.arange(n) / FPS)
    shutter = _shutter(poses, n, readout_s=0.03, estimate=False)
    cam_from_world = np.linalg.inv(poses)
    frame, rows = np.array([1, 2, 3]), np.array([0.0, 240.0, 479.0])
    X = np.array([[0.5, 0.2, 3.0], [-0.4, 0.1, 2.5], [0.0, -0.3, 4.0]])
    p = np.einsum("oij,oj->oi", cam_from_world[frame, :3, :3], X) + cam_from_world[frame, :3, 3]
    from stages.refine.rolling_shutter import row_phase

    first_order, _ = shutter_points(p, shutter.velocity[frame], row_phase(rows, shutter.row_span[frame]), 0.03)
    cams = observation_cameras(cam_from_world, frame, rows, shutter)
    exact = np.einsum("oij,oj->oi", cams[:, :3, :3], X) + cams[:, :3, 3]
    assert np.abs(exact - first_order).max() < 0.05 * np.abs(exact - p).max()
    assert shutter.shift_px(525.0) > 1.0  # a hand-held pan seen through a 30 ms readout: pixels


def test_refine_config_refuses_a_bad_readout_bound() -> None:
    from stages.refine.config import RefineConfig

    with pytest.raises(ValueError, match="max_readout_s"):
        RefineConfig(max_readout_s=0.0)


def test_the_refine_stage_models_the_shutter_only_with_the_lm_solver() -> None:
    import dataclasses

    from stages.refine.config import RefineConfig
    from stages.refine.refine import rolling_shutter

    poses = hand_held(np.arange(4) / FPS)
    k = np.tile(INTRINSICS, (4, 1))
    shutter = rolling_shutter(poses, np.arange(4) / FPS, k, None, RefineConfig())
    assert shutter is not None and np.allclose(shutter.row_span, 2 * INTRINSICS[3])
    scipy_config = RefineConfig(bundle=dataclasses.replace(RefineConfig().bundle, solver="scipy"))
    assert rolling_shutter(poses, np.arange(4) / FPS, k, None, scipy_config) is None
    assert rolling_shutter(poses, np.arange(4) / FPS, k, None, RefineConfig(rolling_shutter=False)) is None


def _probe_adjust(scene: Scene, initial: np.ndarray, shutter: RollingShutter, probe):  # noqa: ANN001, ANN202
    config = BundleConfig(window=40, overlap=10, pixel_sigma=0.3, loss="cauchy", loss_scale=1.0, max_iterations=15)
    return bundle_adjust(initial, scene.intrinsics, scene.tracks, scene.pixels, scene.depths, config=config,
                         shutter=shutter, probe=probe)


def test_the_readout_probe_stops_a_global_shutter_early_and_leaves_a_rolling_one_alone() -> None:
    from stages.refine.bundle import ReadoutNotSeen, ReadoutProbe

    n = 40
    probe = ReadoutProbe(iterations=3, min_shift_px=0.125, focal_px=float(INTRINSICS[0]))
    still = rolling_shutter_scene(n, 0.0, seed=2)
    initial = perturb(still.world_from_cam, seed=3, deg=(0.2, 0.4), cm=(0.5, 1.0))
    with pytest.raises(ReadoutNotSeen) as seen:
        _probe_adjust(still, initial, _shutter(initial, n), probe)
    assert seen.value.iterations == 3 and seen.value.shift_px < 0.125
    rolling = rolling_shutter_scene(n, 0.03)
    initial = perturb(rolling.world_from_cam, seed=1, deg=(0.2, 0.4), cm=(0.5, 1.0))
    probed = _probe_adjust(rolling, initial, _shutter(initial, n), probe)
    unprobed = _probe_adjust(rolling, initial, _shutter(initial, n), None)
    assert probed.readout_s == unprobed.readout_s and np.array_equal(probed.world_from_cam, unprobed.world_from_cam)


def test_the_readout_probe_skips_a_first_window_slower_than_the_sequence() -> None:
    from stages.refine.bundle import ReadoutProbe, _probe_check

    velocity = np.zeros((10, 6))
    velocity[:, 0] = [0.1] * 5 + [1.0] * 5  # a slow start
    shutter = RollingShutter(velocity, np.full(10, HEIGHT - 1.0))
    probe = ReadoutProbe(3, 0.125, float(INTRINSICS[0]))
    assert _probe_check(probe, shutter, 0, 5) is None
    iterations, shift, least = _probe_check(probe, shutter, 0, 10)
    assert iterations == 3 and least == 0.125
    assert shift(0.02) == pytest.approx(shutter.with_readout(0.02).shift_px(float(INTRINSICS[0])))
    assert _probe_check(ReadoutProbe(0, 0.125, 500.0), shutter, 0, 10) is None
    with pytest.raises(ValueError, match="readout_probe_iterations"):
        from stages.refine.config import RefineConfig

        RefineConfig(readout_probe_iterations=-1)
