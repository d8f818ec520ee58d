"""Depth maps re-registered to the colour camera with a rigid ``colour_from_depth`` offset.

Many RGB-D datasets store depth "registered" to the colour image, pixel for pixel, by a factory calibration
that is slightly off (or ignore the offset between the two cameras altogether). When the ingest stage has
estimated that offset (:mod:`stages.ingest.depth_calibration`), every stage reads the depth through
:func:`register_depth`: the depth each colour pixel would have seen, found where that pixel's ray meets the
surface that the depth camera measured.

Both images share the pinhole intrinsics K of the frame (the depth is stored on the colour grid).
"""

from __future__ import annotations

import numpy as np

REGISTRATION_ITERATIONS = 3  # fixed-point steps from the forward splat: parallax changes little with depth
BACK_PROJECTION_TOLERANCE_PX = 0.75  # a found surface point must land this close to its own colour pixel
SMOOTH_PATCH_RELATIVE = 0.03  # bilinear only where the 2 x 2 patch spans less than this share (+ 5 mm)


def lift(k: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Pixel positions x, y [K] with z-depths [K] -> camera-frame points [K x 3] (pinhole k: [3 x 3])."""
    return np.stack([(x - k[0, 2]) / k[0, 0] * z, (y - k[1, 2]) / k[1, 1] * z, z], axis=1)


def project(k: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points [K x 3] -> pixel positions (x [K], y [K]) (pinhole k: [3 x 3]; z floored at 1e-6)."""
    z = np.maximum(points[:, 2], 1e-6)
    return k[0, 0] * points[:, 0] / z + k[0, 2], k[1, 1] * points[:, 1] / z + k[1, 2]


def _forward_splat(depth: np.ndarray, k: np.ndarray, colour_from_depth: np.ndarray) -> np.ndarray:
    """Each valid depth pixel moved to the colour pixel nearest to where it lands, the nearest depth winning.

    depth: [H x W] metres (0 = invalid); k: [3 x 3] -> [H x W] metres in the colour camera (0 = nothing landed)
    """
    h, w = depth.shape
    v, u = np.nonzero(depth > 0)
    points = lift(k, u, v, depth[v, u].astype(np.float64))
    moved = points @ colour_from_depth[:3, :3].T + colour_from_depth[:3, 3]
    moved = moved[moved[:, 2] > 1e-3]
    x, y = project(k, moved)
    cols, rows = np.rint(x).astype(np.int64), np.rint(y).astype(np.int64)
    inside = (cols >= 0) & (cols < w) & (rows >= 0) & (rows < h)
    index, zc = rows[inside] * w + cols[inside], moved[inside, 2]
    order = np.lexsort((zc, index))  # by pixel, nearest first
    index, zc = index[order], zc[order]
    first = np.r_[True, index[1:] != index[:-1]]
    out = np.zeros(h * w)
    out[index[first]] = zc[first]
    return out.reshape(h, w)


def _sample(depth: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Depth at sub-pixel positions: bilinear on smooth 2 x 2 patches, else the nearest pixel; 0 outside.

    depth: [H x W]; x, y: [K] -> [K]"""
    h, w = depth.shape
    x0, y0 = np.clip(np.floor(x), 0, w - 2).astype(np.int64), np.clip(np.floor(y), 0, h - 2).astype(np.int64)
    patch = np.stack([depth[y0, x0], depth[y0, x0 + 1], depth[y0 + 1, x0], depth[y0 + 1, x0 + 1]], axis=1)
    ax, ay = np.clip(x - x0, 0.0, 1.0), np.clip(y - y0, 0.0, 1.0)
    weights = np.stack([(1 - ax) * (1 - ay), ax * (1 - ay), (1 - ax) * ay, ax * ay], axis=1)
    lo, hi = patch.min(axis=1), patch.max(axis=1)
    within = (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)
    smooth = within & (lo > 0) & (hi - lo < SMOOTH_PATCH_RELATIVE * lo + 0.005)
    near = (x > -0.5) & (x < w - 0.5) & (y > -0.5) & (y < h - 0.5)
    nearest = depth[np.clip(np.rint(y).astype(np.int64), 0, h - 1), np.clip(np.rint(x).astype(np.int64), 0, w - 1)]
    return np.where(smooth, (patch * weights).sum(axis=1), np.where(near, nearest, 0.0))


def register_depth(depth: np.ndarray, k: np.ndarray, colour_from_depth: np.ndarray) -> np.ndarray:
    """The depth map as the colour camera would have seen it.

    For each colour pixel, start from the forward splat's depth there (or a neighbour's, for the splat's
    holes), move along the pixel's ray into the depth camera, read the measured depth where it lands and
    repeat. Pixels whose surface point does not come back to them (occluded in the depth camera, or off its
    image) get no depth.

    depth: [H x W] metres (0 = invalid) in the depth camera; k: [3 x 3] pinhole intrinsics of both;
    colour_from_depth: [4 x 4] -> [H x W] float32 metres on the colour grid (0 = invalid)
    """
    import cv2

    depth = np.asarray(depth, dtype=np.float64)
    h, w = depth.shape
    start = _forward_splat(depth, k, colour_from_depth)
    grown = cv2.dilate(start.astype(np.float32), np.ones((3, 3), np.uint8)).astype(np.float64)
    start = np.where(start > 0, start, grown)
    v, u = np.nonzero(start > 0)
    z = start[v, u]
    ray = lift(k, u, v, np.ones(len(u)))
    depth_from_colour = np.linalg.inv(colour_from_depth)
    found = np.zeros(len(u), dtype=bool)
    surface = np.zeros((len(u), 3))
    for _ in range(REGISTRATION_ITERATIONS):
        in_depth = (ray * z[:, None]) @ depth_from_colour[:3, :3].T + depth_from_colour[:3, 3]
        xd, yd = project(k, in_depth)
        measured = _sample(depth, xd, yd)
        found = measured > 0
        surface = lift(k, xd, yd, measured) @ colour_from_depth[:3, :3].T + colour_from_depth[:3, 3]
        z = np.where(found, surface[:, 2], z)
    x, y = project(k, surface)
    back = np.hypot(x - u, y - v)
    good = found & (surface[:, 2] > 1e-3) & (back < BACK_PROJECTION_TOLERANCE_PX)
    out = np.zeros((h, w), dtype=np.float32)
    out[v[good], u[good]] = surface[good, 2]
    return out
