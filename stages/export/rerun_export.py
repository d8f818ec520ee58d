"""A Rerun recording per sequence (``<seq>.rrd``): scrub through the frames in the Rerun viewer.

Entities (world axes as the poses: the first camera's world, OpenCV camera axes x right, y down, z
forward):
  - ``world/trajectory``: the camera path (static), one strip per run of frames of the same pose kind;
  - ``world/points``: fused points, depth pixels of every ``point_stride``-th measured frame moved to world
    and thinned on a voxel grid (static);
  - ``world/camera`` on the ``frame`` timeline: the camera pose (Transform3D), with ``world/camera/image``
    its Pinhole and its colour image (JPEG, downscaled to ``image_width``), and ``pose_kind`` as text.

Needs the optional ``rerun-sdk`` (``pip install syncpose[rerun]``). Intrinsics are written as the frames
hold them (ETH3D convention; half a pixel does not matter for viewing).
"""

from __future__ import annotations

import logging
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa

from stages.common import InputError
from stages.common.progress import track

from .inputs import join_frames_and_poses
from .mesh import read_image
from .paths import sequence_dir

logger = logging.getLogger("syncpose.export")

KIND_COLOURS = {"registered": (40, 110, 220), "interpolated": (240, 140, 20), "bridged": (150, 60, 190),
                None: (90, 90, 90)}


class RerunUnavailable(RuntimeError):
    """rerun-sdk is not installed."""


@dataclass(frozen=True)
class RerunConfig:
    image_width: int = 320  # colour images are downscaled to this width (intrinsics scaled with them)
    jpeg_quality: int = 85
    point_stride: int = 10  # fuse the depth of every k-th measured frame into the point cloud
    point_pixels: int = 4000  # depth pixels sampled per fused frame
    point_voxel_m: float = 0.01  # one point per voxel of this size


def require_rerun():  # noqa: ANN201 - returns the rerun module
    try:
        import rerun as rr
    except ImportError as exc:
        raise RerunUnavailable("export --format rerun needs the optional rerun-sdk: pip install 'syncpose[rerun]' "
                               "(or pip install rerun-sdk)") from exc
    return rr


def world_points(depth_m: np.ndarray, colour: np.ndarray, K: np.ndarray, world_from_cam: np.ndarray,
                 samples: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Up to ``samples`` valid depth pixels of [H x W] metres moved to world: ([P x 3], colours [P x 3] uint8)."""
    v, u = np.nonzero(depth_m > 0)
    if len(u) > samples:
        pick = rng.choice(len(u), samples, replace=False)
        u, v = u[pick], v[pick]
    z = depth_m[v, u]
    cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=1)
    return cam @ world_from_cam[:3, :3].T + world_from_cam[:3, 3], colour[v, u]


def voxel_thin(points: np.ndarray, colours: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """One point (the first) per occupied voxel of [P x 3] points."""
    if not len(points):
        return points, colours
    keys = np.floor(points / voxel).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    first.sort()
    return points[first], colours[first]


def write_rerun(frames: pa.Table, poses: pa.Table, out_dir: Path, config: RerunConfig | None = None,
                seed: int = 0) -> list[Path]:
    """Write ``out_dir/<seq>.rrd`` (atomically: a killed write leaves only a ``.*.tmp`` file); returns it."""
    rr = require_rerun()
    config = config or RerunConfig()
    kinds_by_frame: dict[int, str | None] = {}
    if "pose_kind" in poses.column_names:
        kinds_by_frame = dict(zip(poses.column("frame_index").to_pylist(), poses.column("pose_kind").to_pylist()))
    posed = join_frames_and_poses(frames, poses)
    kinds = [kinds_by_frame.get(int(i)) for i in posed.frame_index]
    path = sequence_dir(out_dir, posed.sequence).with_suffix(".rrd")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    rng = np.random.default_rng(seed)
    try:
        rec = rr.RecordingStream("syncpose", recording_id=f"syncpose-{posed.sequence}", send_properties=False)
        rec.save(tmp)
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Y_DOWN, static=True)
        positions = posed.world_from_cam[:, :3, 3]
        strips, colours, start = [], [], 0
        for k in range(1, len(posed) + 1):  # one strip per run of frames of one kind
            if k == len(posed) or kinds[k] != kinds[start]:
                strips.append(positions[max(start - 1, 0):k])
                colours.append(KIND_COLOURS.get(kinds[start], KIND_COLOURS[None]))
                start = k
        rec.log("world/trajectory", rr.LineStrips3D(strips, colors=colours), static=True)
        cloud, cloud_colours = [], []
        measured = {k: n for n, k in enumerate(k for k in range(len(posed)) if kinds[k] != "interpolated")}
        t0 = float(posed.timestamp[0])
        for k in track(range(len(posed)), f"{posed.sequence}: rerun recording", total=len(posed)):
            colour = read_image(posed.rgb_path[k], cv2.IMREAD_COLOR, "colour")
            h, w = colour.shape[:2]
            scale = min(1.0, config.image_width / w)
            small = cv2.resize(colour, (max(1, round(w * scale)), max(1, round(h * scale))),
                               interpolation=cv2.INTER_AREA) if scale < 1 else colour
            K = np.array([[posed.fx[k], 0, posed.cx[k]], [0, posed.fy[k], posed.cy[k]], [0, 0, 1]])
            Ks = K.copy()
            Ks[:2] *= scale
            rec.set_time("frame", sequence=int(posed.frame_index[k]))
            rec.set_time("time", duration=float(posed.timestamp[k]) - t0)
            T = posed.world_from_cam[k]
            rec.log("world/camera", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
            rec.log("world/camera/image", rr.Pinhole(image_from_camera=Ks, resolution=[small.shape[1], small.shape[0]],
                                                     camera_xyz=rr.ViewCoordinates.RDF))
            ok, jpeg = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, config.jpeg_quality])
            if not ok:
                raise InputError(posed.rgb_path[k], "colour image could not be re-encoded as JPEG")
            rec.log("world/camera/image", rr.EncodedImage(contents=jpeg.tobytes(), media_type="image/jpeg"))
            rec.log("world/camera/pose_kind", rr.TextLog(str(kinds[k] or "unknown")))
            if k in measured and measured[k] % config.point_stride == 0:
                raw = read_image(posed.depth_path[k], cv2.IMREAD_UNCHANGED, "depth")
                depth = raw.astype(np.float32) / np.float32(posed.depth_scale[k])
                if depth.shape != colour.shape[:2]:
                    raise InputError(posed.depth_path[k], f"depth image is {depth.shape[::-1]}, colour {colour.shape[1::-1]}")
                pts, cols = world_points(depth, colour[:, :, ::-1], K, T, config.point_pixels, rng)
                cloud.append(pts)
                cloud_colours.append(cols)
        if cloud:
            pts, cols = voxel_thin(np.concatenate(cloud), np.concatenate(cloud_colours), config.point_voxel_m)
            rec.log("world/points", rr.Points3D(pts, colors=cols, radii=config.point_voxel_m / 2), static=True)
        rec.flush()
        rec.disconnect()
        os.chmod(tmp, 0o644)  # mkstemp makes 0600 files; exports are meant to be shared
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    logger.info("%s: wrote Rerun recording of %d frames -> %s", posed.sequence, len(posed), path)
    return [path]
