"""Round trips for every export format: write, read back with an independent reader, poses equal to 1e-6."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from stages.common import read_tum_trajectory
from stages.export import ExportFormat, export_sequence, poses_from_ground_truth
from tests.export.frames_factory import DEPTH_SCALE, INTRINSICS, SIZE, make_frames, make_poses, random_trajectory

TOL = 1e-6
OPENGL_FLIP = np.diag([1.0, -1.0, -1.0, 1.0])


@pytest.fixture
def scene(tmp_path: Path):
    rng = np.random.default_rng(1)
    poses = random_trajectory(12, rng)
    frames = make_frames(tmp_path / "data", poses)
    keep = [0, 1, 2, 3, 5, 6, 7, 8, 9, 11]  # frames 4 and 10 lost
    return frames, make_poses(frames, poses, keep=keep), poses, keep


def test_tum_round_trip_with_runtime(scene, tmp_path: Path) -> None:
    frames, poses, truth, keep = scene
    written = export_sequence(ExportFormat.TUM, frames, poses, tmp_path / "out", runtime_s=12.5)
    assert sorted(p.name for p in written) == ["seq_a.txt", "seq_a_runtime.txt"]
    traj = read_tum_trajectory(tmp_path / "out" / "seq_a.txt")
    np.testing.assert_allclose(traj.timestamps, frames.column("timestamp").to_numpy()[keep], atol=1e-6)
    np.testing.assert_allclose(traj.world_from_cam, truth[keep], atol=TOL)
    assert float((tmp_path / "out" / "seq_a_runtime.txt").read_text()) == 12.5


def test_tum_without_runtime_writes_only_the_trajectory(scene, tmp_path: Path) -> None:
    frames, poses, _, _ = scene
    written = export_sequence("tum", frames, poses, tmp_path)
    assert [p.name for p in written] == ["seq_a.txt"]
    assert not (tmp_path / "seq_a_runtime.txt").exists()


def _check_colmap_model(rec: pycolmap.Reconstruction, frames, truth, keep) -> None:
    fx, fy, cx, cy = INTRINSICS
    assert rec.num_cameras() == 1
    camera = next(iter(rec.cameras.values()))
    assert camera.model == pycolmap.CameraModelId.PINHOLE
    assert (camera.width, camera.height) == SIZE
    np.testing.assert_allclose(camera.params, [fx, fy, cx + 0.5, cy + 0.5], atol=1e-12)
    assert rec.num_reg_images() == len(keep)
    names = [Path(p).relative_to(Path(p).parents[1]).as_posix() for p in frames.column("rgb_path").to_pylist()]
    for image in rec.images.values():
        i = image.image_id - 1
        assert i in keep
        assert image.name == names[i]
        assert image.name.startswith("rgb/")
        cam_from_world = np.vstack([image.cam_from_world().matrix(), [0, 0, 0, 1]])
        np.testing.assert_allclose(np.linalg.inv(cam_from_world), truth[i], atol=TOL)


def test_colmap_round_trip_binary_and_text(scene, tmp_path: Path) -> None:
    frames, poses, truth, keep = scene
    written = export_sequence(ExportFormat.COLMAP, frames, poses, tmp_path / "out")
    seq = tmp_path / "out" / "seq_a"
    for name in ("cameras.bin", "images.bin", "points3D.bin"):
        assert seq / "sparse" / "0" / name in written
    for name in ("cameras.txt", "images.txt", "points3D.txt"):
        assert seq / "sparse_text" / name in written
    assert all(p.is_file() for p in written)
    _check_colmap_model(pycolmap.Reconstruction(seq / "sparse" / "0"), frames, truth, keep)
    text_model = pycolmap.Reconstruction()
    text_model.read_text(seq / "sparse_text")
    _check_colmap_model(text_model, frames, truth, keep)
    assert str(tmp_path / "data" / "seq_a") in (seq / "colmap_README.txt").read_text()
    assert not [p for p in (seq / "sparse").iterdir() if p.name.startswith(".")]  # no temp folders left


def test_colmap_images_txt_is_cam_from_world_scalar_first(scene, tmp_path: Path) -> None:
    frames, poses, truth, keep = scene
    export_sequence(ExportFormat.COLMAP, frames, poses, tmp_path)
    lines = [l for l in (tmp_path / "seq_a" / "sparse_text" / "images.txt").read_text().splitlines()
             if l and not l.startswith("#")]
    first = lines[0].split()  # IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME
    i = int(first[0]) - 1
    qw, qx, qy, qz, tx, ty, tz = map(float, first[1:8])
    from scipy.spatial.transform import Rotation

    rot = Rotation.from_quat([qx, qy, qz, qw]).as_matrix()
    world_from_cam = truth[i]
    np.testing.assert_allclose(rot, world_from_cam[:3, :3].T, atol=TOL)
    np.testing.assert_allclose([tx, ty, tz], -world_from_cam[:3, :3].T @ world_from_cam[:3, 3], atol=TOL)


def test_colmap_reexport_replaces_the_model(scene, tmp_path: Path) -> None:
    frames, poses, truth, keep = scene
    export_sequence(ExportFormat.COLMAP, frames, poses, tmp_path)
    fewer = make_poses(frames, truth, keep=[0, 1, 2])
    export_sequence(ExportFormat.COLMAP, frames, fewer, tmp_path)
    assert pycolmap.Reconstruction(tmp_path / "seq_a" / "sparse" / "0").num_reg_images() == 3


def test_colmap_one_camera_per_distinct_intrinsics(tmp_path: Path) -> None:
    truth = random_trajectory(4, np.random.default_rng(2))
    other = (600.0, 601.0, 300.0, 200.0)
    frames = make_frames(tmp_path, truth, intrinsics=[INTRINSICS, INTRINSICS, other, other])
    export_sequence(ExportFormat.COLMAP, frames, poses_from_ground_truth(frames), tmp_path / "out")
    rec = pycolmap.Reconstruction(tmp_path / "out" / "seq_a" / "sparse" / "0")
    assert rec.num_cameras() == 2
    for image in rec.images.values():
        expected = INTRINSICS if image.image_id <= 2 else other
        np.testing.assert_allclose(rec.cameras[image.camera_id].params, np.add(expected, [0, 0, 0.5, 0.5]))


def test_nerfstudio_round_trip(scene, tmp_path: Path) -> None:
    frames, poses, truth, keep = scene
    (path,) = export_sequence(ExportFormat.NERFSTUDIO, frames, poses, tmp_path / "out")
    assert path == tmp_path / "out" / "seq_a" / "transforms.json"
    meta = json.loads(path.read_text())
    fx, fy, cx, cy = INTRINSICS
    assert meta["camera_model"] == "OPENCV"
    assert (meta["fl_x"], meta["fl_y"], meta["cx"], meta["cy"]) == (fx, fy, cx + 0.5, cy + 0.5)
    assert (meta["w"], meta["h"]) == SIZE
    assert meta["depth_unit_scale_factor"] == pytest.approx(1 / DEPTH_SCALE)
    assert len(meta["frames"]) == len(keep)
    rgb = frames.column("rgb_path").to_pylist()
    depth = frames.column("depth_path").to_pylist()
    for i, frame in zip(keep, meta["frames"]):
        assert (path.parent / frame["file_path"]).resolve() == Path(rgb[i]).resolve()
        assert (path.parent / frame["depth_file_path"]).resolve() == Path(depth[i]).resolve()
        assert not Path(frame["file_path"]).is_absolute()
        opengl = np.asarray(frame["transform_matrix"])
        # OpenGL camera: looks down -z, so its -z axis is our camera's +z (optical axis).
        np.testing.assert_allclose(-opengl[:3, 2], truth[i][:3, 2], atol=TOL)
        np.testing.assert_allclose(opengl @ OPENGL_FLIP, truth[i], atol=TOL)


def test_nerfstudio_per_frame_intrinsics_when_they_differ(tmp_path: Path) -> None:
    truth = random_trajectory(2, np.random.default_rng(3))
    other = (600.0, 601.0, 300.0, 200.0)
    frames = make_frames(tmp_path, truth, intrinsics=[INTRINSICS, other])
    (path,) = export_sequence(ExportFormat.NERFSTUDIO, frames, poses_from_ground_truth(frames), tmp_path)
    meta = json.loads(path.read_text())
    assert "fl_x" not in meta
    assert [f["fl_x"] for f in meta["frames"]] == [INTRINSICS[0], other[0]]
    assert [f["cy"] for f in meta["frames"]] == [INTRINSICS[3] + 0.5, other[3] + 0.5]


def test_scannet_round_trip(scene, tmp_path: Path) -> None:
    frames, poses, truth, keep = scene
    written = export_sequence(ExportFormat.SCANNET, frames, poses, tmp_path / "out")
    seq = tmp_path / "out" / "seq_a"
    # every frame has a pose file; frames without a pose hold -inf, as ScanNet marks invalid poses
    assert sorted(p.name for p in (seq / "pose").iterdir()) == sorted(f"{i}.txt" for i in range(frames.num_rows))
    for i in range(frames.num_rows):
        expected = truth[i] if i in keep else np.full((4, 4), -np.inf)
        np.testing.assert_allclose(np.loadtxt(seq / "pose" / f"{i}.txt"), expected, atol=TOL)
    fx, fy, cx, cy = INTRINSICS
    K = np.array([[fx, 0, cx, 0], [0, fy, cy, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    np.testing.assert_allclose(np.loadtxt(seq / "intrinsic" / "intrinsic_color.txt"), K)
    np.testing.assert_allclose(np.loadtxt(seq / "intrinsic" / "intrinsic_depth.txt"), K)
    np.testing.assert_allclose(np.loadtxt(seq / "intrinsic" / "extrinsic_depth.txt"), np.eye(4))
    np.testing.assert_allclose(np.loadtxt(seq / "intrinsic" / "extrinsic_color.txt"), np.eye(4))
    assert all(p.is_file() for p in written) and len(written) == frames.num_rows + 4


def test_scannet_reexport_removes_stale_poses(scene, tmp_path: Path) -> None:
    frames, poses, truth, _ = scene
    export_sequence(ExportFormat.SCANNET, frames, poses, tmp_path)
    export_sequence(ExportFormat.SCANNET, frames, make_poses(frames, truth, keep=[1, 2]), tmp_path)
    pose_dir = tmp_path / "seq_a" / "pose"
    valid = sorted(p.name for p in pose_dir.iterdir() if np.isfinite(np.loadtxt(p)).all())
    assert valid == ["1.txt", "2.txt"]


def test_scannet_refuses_per_frame_intrinsics(tmp_path: Path) -> None:
    truth = random_trajectory(2, np.random.default_rng(4))
    frames = make_frames(tmp_path, truth, intrinsics=[INTRINSICS, (600.0, 601.0, 300.0, 200.0)])
    with pytest.raises(ValueError, match="different intrinsics"):
        export_sequence(ExportFormat.SCANNET, frames, poses_from_ground_truth(frames), tmp_path)
