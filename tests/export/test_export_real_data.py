"""Real TUM data: ground truth exported in every format and read back equal to 1e-6."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pycolmap

from manifests import column_to_matrices
from stages.common import read_tum_trajectory
from stages.export import ExportFormat, export_sequence, poses_from_ground_truth
from tests.export.frames_factory import frames_from_tum_sample

TOL = 1e-6


def test_tum_sample_ground_truth_round_trips_in_every_format(tum_sample: Path, tmp_path: Path) -> None:
    frames, valid = frames_from_tum_sample(tum_sample)
    assert valid.sum() > 100
    poses = poses_from_ground_truth(frames)
    truth, _ = column_to_matrices(poses.column("world_from_cam"))
    index = poses.column("frame_index").to_pylist()
    seq = frames.column("sequence")[0].as_py()
    out = tmp_path / "export"
    for fmt in ExportFormat:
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
