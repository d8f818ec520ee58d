"""nerfstudio ``transforms.json``: camera-to-world in OpenGL camera axes, with depth.

Conventions switched here:
- nerfstudio cameras look down -z with y up (OpenGL); ours look down +z with y down (OpenCV), so
  ``transform_matrix = world_from_cam @ diag(1, -1, -1, 1)`` (flip the camera's y and z axes). The world
  frame is kept as it is (like ``ns-process-data --keep-original-world-coordinate``).
- nerfstudio casts rays through pixel centres at (i + 0.5, j + 0.5) (``Cameras.get_image_coords``,
  ``pixel_offset=0.5``) and reads COLMAP's principal point unchanged, i.e. it uses COLMAP's pixel
  convention: cx, cy get +0.5 from the ETH3D convention.
- ``depth_unit_scale_factor`` multiplies stored depth values into metres: 1 / depth_scale.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import numpy as np

from manifests import atomic_write_json

from .inputs import PosedFrames
from .paths import sequence_dir

logger = logging.getLogger("syncpose.export")

NERFSTUDIO_PIXEL_SHIFT = 0.5  # nerfstudio principal point = ETH3D principal point + 0.5 px
OPENCV_FROM_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])  # its own inverse


def _camera_keys(intrinsics: np.ndarray) -> dict[str, Any]:
    width, height, fx, fy, cx, cy = (float(v) for v in intrinsics)
    return {
        "w": int(width),
        "h": int(height),
        "fl_x": fx,
        "fl_y": fy,
        "cx": cx + NERFSTUDIO_PIXEL_SHIFT,
        "cy": cy + NERFSTUDIO_PIXEL_SHIFT,
        "k1": 0.0,
        "k2": 0.0,
        "p1": 0.0,
        "p2": 0.0,
    }


def transforms_dict(posed: PosedFrames, json_dir: Path) -> dict[str, Any]:
    """The transforms.json content; intrinsics shared at the top level when all frames agree, else per
    frame. Paths are relative to ``json_dir``."""
    scales = np.unique(posed.depth_scale)
    if len(scales) != 1:
        raise ValueError(f"{posed.sequence}: frames have different depth scales {scales.tolist()}; "
                         "nerfstudio's depth_unit_scale_factor is one number per dataset")
    intrinsics = posed.intrinsics()
    shared = bool(len(posed)) and bool(np.all(intrinsics == intrinsics[0]))
    out: dict[str, Any] = {"camera_model": "OPENCV", "depth_unit_scale_factor": 1.0 / float(scales[0])}
    if shared:
        out.update(_camera_keys(intrinsics[0]))
    frames = []
    for k in range(len(posed)):
        frame: dict[str, Any] = {
            "file_path": Path(os.path.relpath(posed.rgb_path[k], json_dir)).as_posix(),
            "depth_file_path": Path(os.path.relpath(posed.depth_path[k], json_dir)).as_posix(),
            # Switch: OpenCV camera axes -> OpenGL camera axes.
            "transform_matrix": (posed.world_from_cam[k] @ OPENCV_FROM_OPENGL).tolist(),
        }
        if not shared:
            frame.update(_camera_keys(intrinsics[k]))
        frames.append(frame)
    out["frames"] = frames
    return out


def write_nerfstudio(posed: PosedFrames, out_dir: Path) -> list[Path]:
    """Write ``<out>/<seq>/transforms.json``; returns it in a list."""
    json_dir = sequence_dir(out_dir, posed.sequence)
    path = atomic_write_json(json_dir / "transforms.json", transforms_dict(posed, json_dir))
    logger.info("%s: wrote nerfstudio transforms with %d frames to %s", posed.sequence, len(posed), path)
    return [path]
