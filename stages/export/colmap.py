"""A COLMAP model (binary and text) written with pycolmap, with PINHOLE cameras and no 3D points.

Conventions switched here:
- COLMAP stores ``cam_from_world`` (we store world_from_cam), quaternion scalar first in images.txt.
- COLMAP puts the centre of the top-left pixel at (0.5, 0.5), ETH3D at (0, 0): cx, cy get +0.5.
Image names are paths relative to the sequence's image root (the folder holding ``rgb/`` and
``depth/``), so that folder is what COLMAP's ``--image_path`` must point at.
"""

from __future__ import annotations

import errno
import logging
import os
from pathlib import Path

import numpy as np
import pycolmap

from manifests import ManifestError, atomic_write_text
from manifests.io import StorageError

from .inputs import PosedFrames
from .paths import atomic_dir, disk_is_full, files_under, sequence_dir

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


def check_written_model(folder: Path, expected: pycolmap.Reconstruction, target: Path) -> None:
    """Read the model just written to ``folder`` back: pycolmap reports no write errors, and a full disk
    leaves it short or empty files (checked here on a full tmpfs). A few milliseconds per 1,000 images.

    Raises:
        StorageError: the model came out short and the disk is full (names ``target``).
        ManifestError: the model came out short for another reason.
    """
    want = (expected.num_cameras(), expected.num_images())
    try:
        back = pycolmap.Reconstruction(str(folder))
        got: tuple[int, int] | None = (back.num_cameras(), back.num_images())
        why = f"{got[0]} camera(s) and {got[1]} image(s) instead of {want[0]} and {want[1]}"
    except Exception as exc:  # pycolmap raises ValueError, IndexError, ... on cut-short files
        got, why = None, f"unreadable ({type(exc).__name__}: {exc})"
    if got == want:
        return
    if disk_is_full(folder):
        raise StorageError(target, "cannot write: the disk is full (the COLMAP model came out short); "
                           "free some space, then run the command again", errno.ENOSPC)
    raise ManifestError(target, f"the COLMAP model pycolmap wrote reads back {why}")


def write_colmap(posed: PosedFrames, out_dir: Path) -> list[Path]:
    """Write ``<out>/<seq>/sparse/0/*.bin``, the same model as text in ``<out>/<seq>/sparse_text/`` and
    ``<out>/<seq>/colmap_README.txt`` (which image folder the names are relative to). Returns the files."""
    seq_dir = sequence_dir(out_dir, posed.sequence)
    root = image_root(posed)
    rec = build_reconstruction(posed, root)
    with atomic_dir(seq_dir / "sparse" / "0") as tmp:
        rec.write_binary(str(tmp))
        check_written_model(tmp, rec, seq_dir / "sparse" / "0")
    with atomic_dir(seq_dir / "sparse_text") as tmp:
        rec.write_text(str(tmp))
        check_written_model(tmp, rec, seq_dir / "sparse_text")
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
