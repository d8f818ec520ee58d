"""Real TUM data: ground truth exported in every pose format and read back equal to 1e-6; fused into a mesh."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pycolmap

from manifests import column_to_matrices
from stages.common import read_tum_trajectory
from stages.export import ExportFormat, export_sequence, poses_from_ground_truth
from stages.export.mesh import mesh_paths
from tests.export.frames_factory import frames_from_tum_sample

TOL = 1e-6
POSE_FORMATS = (ExportFormat.TUM, ExportFormat.COLMAP, ExportFormat.NERFSTUDIO, ExportFormat.SCANNET)


def test_tum_sample_ground_truth_round_trips_in_every_format(tum_sample: Path, tmp_path: Path) -> None:
    frames, valid = frames_from_tum_sample(tum_sample)
    assert valid.sum() > 100
    poses = poses_from_ground_truth(frames)
    truth, _ = column_to_matrices(poses.column("world_from_cam"))
    index = poses.column("frame_index").to_pylist()
    seq = frames.column("sequence")[0].as_py()
    out = tmp_path / "export"
    for fmt in POSE_FORMATS:
        assert export_sequence(fmt, frames, poses, out, runtime_s=3.0)

    traj = read_tum_trajectory(out / f"{seq}.txt")
    np.testing.assert_allclose(traj.world_from_cam, truth, atol=TOL)

    rec = pycolmap.Reconstruction(out / seq / "sparse" / "0")
    assert rec.num_reg_images() == len(index)
    rgb = frames.column("rgb_path").to_pylist()
    for image in rec.images.values():
        k = index.index(image.image_id - 1)
        assert (tum_sample / image.name).resolve() == Path(rgb[image.image_id - 1]).resolve()
        world_from_cam = np.linalg.inv(np.vstack([image.cam_from_world().matrix(), [0, 0, 0, 1]]))
        np.testing.assert_allclose(world_from_cam, truth[k], atol=TOL)
    np.testing.assert_allclose(rec.cameras[1].params, [517.306408, 516.469215, 319.143040, 255.813989])

    meta = json.loads((out / seq / "transforms.json").read_text())
    opengl = np.asarray([f["transform_matrix"] for f in meta["frames"]])
    np.testing.assert_allclose(opengl @ np.diag([1.0, -1, -1, 1]), truth, atol=TOL)
    assert (out / seq / meta["frames"][0]["depth_file_path"]).resolve().is_file()

    for k, i in enumerate(index):
        np.testing.assert_allclose(np.loadtxt(out / seq / "pose" / f"{i}.txt"), truth[k], atol=TOL)


def test_tum_sample_fuses_into_a_mesh(tum_sample: Path, tmp_path: Path) -> None:
    """Real depth (TUM's 5000 units per metre, holes, noise) through TSDF fusion: the first 20 frames (the
    fusion of all 151 takes ~10 s and tests nothing more; tests/export/test_mesh_export.py covers the rest)."""
    import open3d as o3d

    frames, _ = frames_from_tum_sample(tum_sample)
    poses = poses_from_ground_truth(frames)
    head = poses.column("frame_index").to_pylist()[:20]
    frames = frames.filter(np.isin(frames.column("index").to_numpy(), head))
    poses = poses.slice(0, 20)
    out = tmp_path / "mesh"
    assert export_sequence(ExportFormat.MESH, frames, poses, out, runtime_s=3.0)
    seq = frames.column("sequence")[0].as_py()
    ply, preview = mesh_paths(out, seq)
    mesh = o3d.io.read_triangle_mesh(str(ply))
    assert len(mesh.triangles) > 10_000 and preview.stat().st_size > 0
    extent = mesh.get_max_bound() - mesh.get_min_bound()
    assert (extent < 8.0).all(), extent  # an office desk, not a depth-scale error of 5x
