"""Loading one RGB-D frame of a frames manifest, and the camera model of that frame.

Pixel convention everywhere: (0, 0) is the centre of the top-left pixel (ETH3D). Depth is returned in
metres (0 = invalid). Lens distortion (OpenCV plumb-bob k1 k2 p1 p2 k3) is recorded per frame by ingest;
:func:`undistort_pixels` maps detected pixel positions to where an ideal pinhole camera with the same
fx fy cx cy would have seen them.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .depth_registration import register_depth
from .errors import InputError

DISTORTION_KEYS = ("k1", "k2", "p1", "p2", "k3")


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics (ETH3D pixel convention) plus optional plumb-bob distortion of one frame."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, float, float, float, float] | None = None

    @classmethod
    def from_row(cls, row: dict[str, Any]) -> Camera:
        """A camera from one row of the frames manifest (a dict as ``Table.to_pylist`` gives)."""
        coeffs = [row.get(k) for k in DISTORTION_KEYS]
        distortion = None
        if any(c is not None for c in coeffs):
            values = tuple(float(c or 0.0) for c in coeffs)
            distortion = values if any(v != 0.0 for v in values) else None
        return cls(int(row["width"]), int(row["height"]), float(row["fx"]), float(row["fy"]),
                   float(row["cx"]), float(row["cy"]), distortion)

    @property
    def matrix(self) -> np.ndarray:
        """[3 x 3] K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def intrinsics(self) -> np.ndarray:
        """[4] (fx, fy, cx, cy)."""
        return np.array([self.fx, self.fy, self.cx, self.cy])

    def undistort_pixels(self, pixels: np.ndarray) -> np.ndarray:
        """pixels: [K x 2] as detected in the (distorted) image -> [K x 2] ideal pinhole pixels."""
        pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        if self.distortion is None or len(pixels) == 0:
            return pixels.copy()
        out = cv2.undistortPoints(pixels.reshape(-1, 1, 2), self.matrix, np.asarray(self.distortion), P=self.matrix)
        return out.reshape(-1, 2)

    def lift(self, pixels: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Back-project undistorted pixels [K x 2] with z-depths [K] -> camera-frame points [K x 3]."""
        x = (pixels[:, 0] - self.cx) / self.fx
        y = (pixels[:, 1] - self.cy) / self.fy
        return np.stack([x * depth, y * depth, depth], axis=1)


@functools.lru_cache(maxsize=16)
def undistortion_maps(camera: Camera) -> tuple[np.ndarray, np.ndarray] | None:
    """(map_x, map_y) [H x W] float32 for ``cv2.remap`` from ``camera``'s distorted image to the ideal pinhole
    grid with the same intrinsics, or None when it has no distortion. Built once per camera model."""
    if camera.distortion is None:
        return None
    return cv2.initUndistortRectifyMap(camera.matrix, np.asarray(camera.distortion), None, camera.matrix,
                                       (camera.width, camera.height), cv2.CV_32FC1)


def _read(path: str, flags: int, what: str) -> np.ndarray:
    image = cv2.imread(path, flags)
    if image is None:
        if not Path(path).exists():
            raise InputError(path, f"{what} image does not exist")
        raise InputError(path, f"{what} image cannot be decoded (corrupt or not an image)")
    return image


def load_grey(row: dict[str, Any]) -> np.ndarray:
    """The frame's colour image as 8-bit grey [H x W]."""
    image = _read(row["rgb_path"], cv2.IMREAD_GRAYSCALE, "colour")
    return image


def load_colour(row: dict[str, Any]) -> np.ndarray:
    """The frame's colour image as RGB uint8 [H x W x 3]."""
    return cv2.cvtColor(_read(row["rgb_path"], cv2.IMREAD_COLOR, "colour"), cv2.COLOR_BGR2RGB)


def load_depth(row: dict[str, Any]) -> np.ndarray:
    """The frame's depth map in metres [H x W] float32 (0 = invalid), re-registered to the colour camera where
    ingest estimated and applied a colour-to-depth offset (the row's ``colour_from_depth``)."""
    raw = _read(row["depth_path"], cv2.IMREAD_UNCHANGED, "depth")
    if raw.ndim != 2:
        raise InputError(row["depth_path"], f"depth image must have one channel, got shape {raw.shape}")
    depth = raw.astype(np.float32) / np.float32(row["depth_scale"])
    offset = row.get("colour_from_depth")
    if offset is not None:
        depth = register_depth(depth, Camera.from_row(row).matrix, np.asarray(offset, dtype=np.float64).reshape(4, 4))
    return depth


def depth_grid(depth: np.ndarray, samples: int) -> tuple[np.ndarray, np.ndarray]:
    """The valid depth pixels of a regular grid of about ``samples`` pixels, in row-major order.

    depth: [H x W] metres (0 = invalid) -> ([P x 2] (x, y) pixels float64, [P] depths float64)
    """
    step = max(1, int(round(np.sqrt(depth.size / samples))))
    rows, cols = np.mgrid[0:depth.shape[0]:step, 0:depth.shape[1]:step]
    z = depth[rows, cols].reshape(-1).astype(np.float64)
    pixels = np.stack([cols.reshape(-1), rows.reshape(-1)], axis=1).astype(np.float64)
    ok = z > 0
    return pixels[ok], z[ok]


def depth_edges(depth: np.ndarray, max_relative_jump: float = 0.05) -> np.ndarray:
    """[H x W] bool: pixels next to a depth discontinuity (a step between 4-neighbours of more than
    ``max_relative_jump`` of the larger depth plus 1 cm) or missing depth. A slanted surface has no edges.

    depth: [H x W] metres (0 = invalid)"""
    d = depth.astype(np.float32)
    edges = d <= 0
    dx = np.abs(np.diff(d, axis=1)) > max_relative_jump * np.maximum(d[:, 1:], d[:, :-1]) + 0.01
    dy = np.abs(np.diff(d, axis=0)) > max_relative_jump * np.maximum(d[1:], d[:-1]) + 0.01
    edges[:, 1:] |= dx
    edges[:, :-1] |= dx
    edges[1:] |= dy
    edges[:-1] |= dy
    return edges


def sample_depth(depth: np.ndarray, pixels: np.ndarray, max_relative_jump: float = 0.05,
                 min_depth: float = 0.1, max_depth: float = 10.0, edge_radius: int = 1) -> np.ndarray:
    """Depth at the nearest pixel of each position, 0 where invalid or on a depth edge.

    A position is on an edge when its 3x3 neighbourhood has a missing value or spans more than
    ``max_relative_jump`` of its depth (plus 1 cm): lifting there mixes foreground and background. With
    ``edge_radius`` > 1 it is also on an edge when a :func:`depth_edges` pixel lies within that many pixels
    (a square window): a keypoint whose image patch straddles an occluding contour moves neither with the
    foreground nor with the background.

    depth: [H x W] metres, pixels: [K x 2] (x, y) in the depth image -> [K] metres
    """
    h, w = depth.shape
    cols = np.clip(np.rint(pixels[:, 0]).astype(np.int64), 0, w - 1)
    rows = np.clip(np.rint(pixels[:, 1]).astype(np.int64), 0, h - 1)
    z = depth[rows, cols].astype(np.float64)
    lo = np.full(len(z), np.inf)
    hi = np.zeros(len(z))
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            nz = depth[np.clip(rows + dr, 0, h - 1), np.clip(cols + dc, 0, w - 1)]
            lo = np.minimum(lo, nz)
            hi = np.maximum(hi, nz)
    ok = (z > min_depth) & (z < max_depth) & (lo > 0) & (hi - lo <= max_relative_jump * z + 0.01)
    if edge_radius > 1:
        size = 2 * edge_radius + 1
        near = cv2.dilate(depth_edges(depth, max_relative_jump).astype(np.uint8), np.ones((size, size), np.uint8))
        ok &= near[rows, cols] == 0
    return np.where(ok, z, 0.0)
