"""A COLMAP model (binary and text) written with pycolmap, with PINHOLE cameras and no 3D points.

Conventions switched here:
- COLMAP stores ``cam_from_world`` (we store world_from_cam), quaternion scalar first in images.txt.
- COLMAP puts the centre of the top-left pixel at (0.5, 0.5), ETH3D at (0, 0): cx, cy get +0.5.
Image names are paths relative to the sequence's image root (the folder holding ``rgb/`` and
``depth/``), so that folder is what COLMAP's ``--image_path`` must point at.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np
import pycolmap

from manifests import atomic_write_text

from .inputs import PosedFrames
from .paths import atomic_dir, files_under, sequence_dir

logger = logging.getLogger("syncpose.export")

COLMAP_PIXEL_SHIFT = 0.5  # COLMAP principal point = ETH3D principal point + 0.5 px


def image_root(posed: PosedFrames) -> Path:
    """The deepest folder holding every colour and depth image's folder (e.g. ``<dataset>/<seq>``)."""
    folders = {os.path.dirname(p) for p in posed.rgb_path} | {os.path.dirname(p) for p in posed.depth_path}
    root = Path(os.path.commonpath(sorted(folders)))
    if root in {Path(os.path.dirname(p)) for p in posed.rgb_path}:
        root = root.parent  # colour images sit in the root itself: keep their folder in the names
    return root


def build_reconstruction(posed: PosedFrames, root: Path) -> pycolmap.Reconstruction:
    """A pycolmap Reconstruction with one PINHOLE camera per distinct intrinsics and one registered
    image per posed frame (image_id = frame index + 1, camera ids from 1 in order of first use)."""
    rec = pycolmap.Reconstruction()
    camera_of: dict[tuple[float, ...], int] = {}
    intrinsics = posed.intrinsics()
    for k in range(len(posed)):
        key = tuple(float(v) for v in intrinsics[k])
        if key not in camera_of:
            width, height, fx, fy, cx, cy = key
            camera_id = len(camera_of) + 1
            camera = pycolmap.Camera(
                model="PINHOLE",
                width=int(width),
                height=int(height),
                params=[fx, fy, cx + COLMAP_PIXEL_SHIFT, cy + COLMAP_PIXEL_SHIFT],
                camera_id=camera_id,
            )
            rec.add_camera_with_trivial_rig(camera)
            camera_of[key] = camera_id
        # Switch: world_from_cam -> cam_from_world (rigid inverse).
        world_from_cam = posed.world_from_cam[k]
        rot = world_from_cam[:3, :3].T
        cam_from_world = np.concatenate([rot, (-rot @ world_from_cam[:3, 3])[:, None]], axis=1)
        name = Path(os.path.relpath(posed.rgb_path[k], root)).as_posix()
        image = pycolmap.Image(name=name, camera_id=camera_of[key], image_id=int(posed.frame_index[k]) + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(cam_from_world))
    return rec


def write_colmap(posed: PosedFrames, out_dir: Path) -> list[Path]:
    """Write ``<out>/<seq>/sparse/0/*.bin``, the same model as text in ``<out>/<seq>/sparse_text/`` and
    ``<out>/<seq>/colmap_README.txt`` (which image folder the names are relative to). Returns the files."""
    seq_dir = sequence_dir(out_dir, posed.sequence)
    root = image_root(posed)
    rec = build_reconstruction(posed, root)
    with atomic_dir(seq_dir / "sparse" / "0") as tmp:
        rec.write_binary(str(tmp))
    with atomic_dir(seq_dir / "sparse_text") as tmp:
        rec.write_text(str(tmp))
    readme = atomic_write_text(
        seq_dir / "colmap_README.txt",
        f"COLMAP model of {posed.sequence}: {len(posed)} posed images, {rec.num_cameras()} PINHOLE camera(s), "
        "no 3D points.\n"
        f"Image names are relative to: {root}\n"
        f"e.g. colmap point_triangulator --image_path {root} --input_path sparse/0 ...\n",
    )
    logger.info(
        "%s: wrote COLMAP model (%d images, %d cameras) to %s; image names relative to %s",
        posed.sequence, len(posed), rec.num_cameras(), seq_dir / "sparse" / "0", root,
    )
    return files_under(seq_dir / "sparse" / "0") + files_under(seq_dir / "sparse_text") + [readme]
