"""Hand-held camera paths: valid poses, realistic speed, smoothness, staying in the room, loops."""

from __future__ import annotations

import dataclasses

import numpy as np

from stages.synth import TrajectoryConfig, family_config
from stages.synth.camera_path import WALL_CLEARANCE_M, CameraPath, look_at

ROOM = (2.5, 2.0)


def _path(config: TrajectoryConfig, duration: float = 10.0, seed: int = 0) -> CameraPath:
    return CameraPath(config, ROOM, duration, np.random.default_rng(seed))


def test_poses_are_rigid_and_deterministic() -> None:
    t = np.linspace(0, 10, 301)
    poses = _path(TrajectoryConfig()).world_from_cam(t)
    R = poses[:, :3, :3]
    assert np.allclose(R @ np.transpose(R, (0, 2, 1)), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(R), 1.0)
    assert np.allclose(poses[:, 3], [0, 0, 0, 1])
    assert np.array_equal(poses, _path(TrajectoryConfig()).world_from_cam(t))
    assert not np.allclose(poses, _path(TrajectoryConfig(), seed=1).world_from_cam(t))


def test_look_at_uses_opencv_axes() -> None:
    R = look_at(np.zeros((1, 3)), np.array([[1.0, 0.0, 0.0]]))[0]
    # forward +x, right -y (z up), down -z
    assert np.allclose(R[:, 2], [1, 0, 0]) and np.allclose(R[:, 0], [0, -1, 0]) and np.allclose(R[:, 1], [0, 0, -1])


def test_speed_and_turn_rate_are_hand_held() -> None:
    config = family_config("easy").trajectory
    t = np.arange(0, 20, 1 / 30)
    poses = _path(config, 20.0).world_from_cam(t)
    step = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1) * 30
    assert 0.5 * config.speed_mps < np.median(step) < 1.6 * config.speed_mps
    rel = np.einsum("nji,njk->nik", poses[:-1, :3, :3], poses[1:, :3, :3])
    angle = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1))) * 30
    assert np.median(angle) < 40.0  # deg/s: a slow pan
    # Smooth: the path (without the few-Hz hand shake) accelerates like a hand, no jumps.
    accel = np.linalg.norm(np.diff(_path(config, 20.0).positions(t), 2, axis=0), axis=1) * 30 * 30
    assert accel.max() < 1.0


def test_fast_motion_is_faster_and_shakier() -> None:
    t = np.arange(0, 10, 1 / 30)

    def turn(config: TrajectoryConfig) -> float:
        poses = _path(config).world_from_cam(t)
        rel = np.einsum("nji,njk->nik", poses[:-1, :3, :3], poses[1:, :3, :3])
        return float(np.median(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1))))

    assert turn(family_config("fast_motion").trajectory) > 3 * turn(family_config("easy").trajectory)


def test_camera_stays_inside_the_room_and_looks_into_it() -> None:
    for seed in range(5):
        path = _path(dataclasses.replace(TrajectoryConfig(), speed_mps=2.0), 30.0, seed)
        poses = path.world_from_cam(np.linspace(0, 30, 600))
        pos = poses[:, :3, 3]
        assert np.all(np.abs(pos[:, 0]) < ROOM[0] - WALL_CLEARANCE_M + 0.4)
        assert np.all(np.abs(pos[:, 1]) < ROOM[1] - WALL_CLEARANCE_M + 0.4)
        forward = poses[:, :3, 2]
        assert np.all(forward[:, 2] < 0.1)  # level or looking down a little, never at the ceiling
        # The optical axis points towards the room centre half-space.
        assert np.all(np.sum(forward[:, :2] * -pos[:, :2], axis=1) > -0.2)


def test_loops_revisit_the_start() -> None:
    config = dataclasses.replace(TrajectoryConfig(), loops=1.0, wobble_m=0.0, look_wobble_m=0.0, roll_deg=0.0,
                                 shake_deg=0.0, shake_m=0.0)
    path = _path(config, 20.0)
    start, end, middle = path.world_from_cam(np.array([0.0, 20.0, 10.0]))
    assert np.linalg.norm(start[:3, 3] - end[:3, 3]) < 1e-6
    assert np.allclose(start[:3, :3], end[:3, :3], atol=1e-6)
    assert np.linalg.norm(start[:3, 3] - middle[:3, 3]) > 0.5  # it went somewhere in between
