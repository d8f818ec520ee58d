"""The multiview model on real RGB-D frames: six frames of TUM fr1/rpy, random-init features, real depth."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from stages.ingest import IngestConfig, discover_sequences, ingest_sequence
from syncmatch import MultiviewConfig, MultiviewModel
from syncmatch.geometry import pose_errors

FRAMES = (0, 6, 12, 18, 24, 30)  # about one second; the camera turns ~65 degrees about its centre
SCALE = 0.5  # 320 x 240


def _load(tum_sample: Path) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    ref = discover_sequences("tum", tum_sample)[0]
    rows = ingest_sequence(ref, "tum", IngestConfig()).frames.to_pylist()
    images, depths, intrinsics, truth = [], [], [], []
    for k in FRAMES:
        row = rows[k]
        rgb = cv2.cvtColor(cv2.imread(row["rgb_path"]), cv2.COLOR_BGR2RGB)
        depth = cv2.imread(row["depth_path"], cv2.IMREAD_UNCHANGED).astype(np.float32) / row["depth_scale"]
        rgb = cv2.resize(rgb, None, fx=SCALE, fy=SCALE, interpolation=cv2.INTER_AREA)
        depth = cv2.resize(depth, None, fx=SCALE, fy=SCALE, interpolation=cv2.INTER_NEAREST)
        images.append(torch.from_numpy(rgb).permute(2, 0, 1).float() / 255)
        depths.append(torch.from_numpy(depth))
        # Resizing by SCALE about pixel centres: c' = (c + 0.5) * SCALE - 0.5 (ETH3D pixel convention).
        cx, cy = (row["cx"] + 0.5) * SCALE - 0.5, (row["cy"] + 0.5) * SCALE - 0.5
        intrinsics.append(torch.tensor([[row["fx"] * SCALE, 0, cx], [0, row["fy"] * SCALE, cy], [0, 0, 1]]))
        truth.append(np.asarray(row["gt_world_from_cam"]).reshape(4, 4))
    gt = torch.from_numpy(np.stack(truth))
    return torch.stack(images), torch.stack(depths), torch.stack(intrinsics), torch.linalg.inv(gt[0]) @ gt


def test_random_init_model_tracks_real_rotation(tum_sample: Path) -> None:
    images, depth, intrinsics, truth = _load(tum_sample)
    model = MultiviewModel(MultiviewConfig()).eval()
    with torch.no_grad():
        out = model(images, depth, intrinsics, torch.Generator().manual_seed(0))
    rot_err, trans_err = pose_errors(out.world_from_cam, truth)
    motion_rot, _ = pose_errors(torch.eye(4, dtype=torch.float64).expand_as(truth), truth)
    assert motion_rot.max() > 50.0  # the clip really turns
    assert rot_err.max() < 6.0, rot_err  # random features, distorted fr1 images: degrees, not tens of degrees
    assert trans_err.max() < 0.10, trans_err
    assert (rot_err[1:] < 0.2 * motion_rot[1:]).all()
