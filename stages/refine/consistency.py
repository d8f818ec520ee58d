"""Dense depth consistency of a trajectory, without ground truth.

The pairs that made a trajectory were judged on sparse keypoints; the depth maps are a second, dense
witness. For frames ``gap`` apart, frame j's depth pixels are lifted, moved into camera i with the
estimated poses and projected; where camera i sees them and measured a depth, the two depths should agree.
A right trajectory makes most of them agree (up to occlusions and sensor noise); a trajectory whose
motion is wrong (too short, rotated, slid) does not, once the frames are far enough apart for the error to
show. The median agreement over the sequence's frame pairs goes into the quality verdict; a continuous
residual over several gaps compares two passes of the estimator (:mod:`stages.refine.pass_choice`).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from stages.common.rgbd import Camera, depth_grid, load_depth


def lifted_depth_grid(depth: np.ndarray, camera: Camera, samples: int) -> np.ndarray:
    """The valid depth pixels of a regular grid of about ``samples`` (:func:`depth_grid`), lifted into the
    camera. depth: [H x W] metres (0 = invalid) -> [P x 3]"""
    pixels, z = depth_grid(depth, samples)
    return camera.lift(camera.undistort_pixels(pixels), z)


def depths_seen(points: np.ndarray, depth: np.ndarray, camera: Camera, min_visible: float = 0.2
                ) -> tuple[np.ndarray, np.ndarray] | None:
    """Points in a camera's frame projected to its nearest pixels: (their depth [V], the depth measured there
    [V]) for the V that land where the camera measured depth; None when fewer than ``min_visible`` of them do.

    points: [P x 3], depth: [H x W] metres (0 = invalid)."""
    front = points[:, 2] > 0.05
    u = camera.fx * points[:, 0] / np.where(front, points[:, 2], 1.0) + camera.cx
    v = camera.fy * points[:, 1] / np.where(front, points[:, 2], 1.0) + camera.cy
    cols, rows = np.rint(u).astype(np.int64), np.rint(v).astype(np.int64)
    inside = front & (cols >= 0) & (cols < depth.shape[1]) & (rows >= 0) & (rows < depth.shape[0])
    measured = np.zeros(len(points))
    measured[inside] = depth[rows[inside], cols[inside]]
    visible = inside & (measured > 0)
    if visible.sum() < min_visible * len(points):
        return None
    return points[visible, 2], measured[visible]


def share_within(predicted: np.ndarray, measured: np.ndarray, relative_tolerance: float, floor_m: float) -> float:
    """Share of ``predicted`` [V] depths within ``relative_tolerance`` * measured + ``floor_m`` of ``measured`` [V]."""
    return float((np.abs(predicted - measured) < relative_tolerance * measured + floor_m).mean())


def warped_depths(depth_i: np.ndarray, depth_j: np.ndarray, camera: Camera, cam_i_from_cam_j: np.ndarray,
                  samples: int = 3000, min_visible: float = 0.2) -> tuple[np.ndarray, np.ndarray] | None:
    """Frame j's depth pixels moved into camera i: (predicted depth [V], depth i measured there [V]) for
    the V that land where i measured depth; None when fewer than ``min_visible`` of them (or < 50) do.

    depth_i, depth_j: [H x W] metres (0 = invalid); cam_i_from_cam_j: [4 x 4]."""
    points = lifted_depth_grid(depth_j, camera, samples)
    if len(points) < 50:
        return None
    return depths_seen(points @ cam_i_from_cam_j[:3, :3].T + cam_i_from_cam_j[:3, 3], depth_i, camera, min_visible)


def pair_agreement(depth_i: np.ndarray, depth_j: np.ndarray, camera: Camera, cam_i_from_cam_j: np.ndarray,
                   samples: int = 3000, relative_tolerance: float = 0.03, min_visible: float = 0.2) -> float | None:
    """Share of frame j's depth pixels that land in frame i with a depth within ``relative_tolerance`` (+1 cm)
    of frame i's measurement; None when fewer than ``min_visible`` of them land where i measured depth.

    depth_i, depth_j: [H x W] metres (0 = invalid); cam_i_from_cam_j: [4 x 4]."""
    warped = warped_depths(depth_i, depth_j, camera, cam_i_from_cam_j, samples, min_visible)
    if warped is None:
        return None
    return share_within(*warped, relative_tolerance, 0.01)


def depth_agreement(frames: list[dict[str, Any]], world_from_cam: np.ndarray, registered: np.ndarray,
                    gap: int = 10, max_pairs: int = 60, samples: int = 3000) -> float | None:
    """Median :func:`pair_agreement` over up to ``max_pairs`` evenly spread frame pairs (i, i + gap) of
    registered frames (a shorter gap for short sequences); None when no pair overlaps.

    frames: rows of the frames manifest, world_from_cam: [N x 4 x 4], registered: [N] bool."""
    n = len(frames)
    gap = max(1, min(gap, n // 2))
    starts = [i for i in range(n - gap) if registered[i] and registered[i + gap]]
    if not starts:
        return None
    chosen = [starts[k] for k in np.unique(np.linspace(0, len(starts) - 1, min(max_pairs, len(starts))).astype(int))]
    values = []
    for i in chosen:
        j = i + gap
        relative = np.linalg.inv(world_from_cam[i]) @ world_from_cam[j]
        value = pair_agreement(load_depth(frames[i]), load_depth(frames[j]), Camera.from_row(frames[i]), relative,
                               samples)
        if value is not None:
            values.append(value)
    return float(np.median(values)) if values else None


def pair_residuals(frames: list[dict[str, Any]], trajectories: list[np.ndarray], gaps: tuple[int, ...] = (5, 10, 20),
                   pairs_per_gap: int = 40, samples: int = 3000, cap: float = 0.05) -> np.ndarray:
    """[T x P] for T trajectories [N x 4 x 4] (world_from_cam) of the same frames: per frame pair, the mean
    relative depth disagreement |predicted - measured| / measured, each pixel's capped at ``cap``
    (occlusions and outliers count once, not without bound), over up to ``pairs_per_gap`` evenly spread
    frame pairs (i, i + gap) per gap; the same pairs for every trajectory (a pair one trajectory moves out
    of view scores ``cap`` there; pairs no trajectory overlaps are left out, so P may be 0).

    A score for comparing trajectories of the same frames (lower is better). It reads the depth maps only,
    so it does not favour the features a trajectory came from; it does favour trajectories that align the
    depth maps themselves (depth ICP) where depth and colour disagree, so it is meant for two passes of one
    method, not for ranking methods."""
    columns = []
    for i, j in spread_pairs(len(frames), gaps, pairs_per_gap):
        i, j = int(i), int(j)
        depth_i, depth_j, camera = load_depth(frames[i]), load_depth(frames[j]), Camera.from_row(frames[i])
        pair: list[float | None] = []
        for world_from_cam in trajectories:
            relative = np.linalg.inv(world_from_cam[i]) @ world_from_cam[j]
            warped = warped_depths(depth_i, depth_j, camera, relative, samples)
            pair.append(None if warped is None else
                        float(np.minimum(np.abs(warped[0] - warped[1]) / warped[1], cap).mean()))
        if any(v is not None for v in pair):
            columns.append([cap if v is None else v for v in pair])
    return np.array(columns, dtype=np.float64).reshape(-1, len(trajectories)).T


def spread_pairs(n: int, gaps: tuple[int, ...], pairs_per_gap: int) -> np.ndarray:
    """[P x 2] frame pairs (i, i + gap): up to ``pairs_per_gap`` evenly spread ones per gap below ``n``."""
    pairs = [(int(i), int(i) + gap) for gap in gaps if 0 < gap < n
             for i in np.unique(np.linspace(0, n - gap - 1, pairs_per_gap).astype(int))]
    return np.array(pairs, dtype=np.int64).reshape(-1, 2)


def displacement_sq(points: np.ndarray, error: np.ndarray) -> float:
    """Mean squared distance [m^2] that ``error`` [4 x 4] moves ``points`` [P x 3] (0 for the identity)."""
    moved = points @ error[:3, :3].T + error[:3, 3] - points
    return float((moved**2).sum(axis=1).mean())


def odometry_disagreement(frames: list[dict[str, Any]], trajectories: list[np.ndarray],
                          gaps: tuple[int, ...] = (5, 10, 20), pairs_per_gap: int = 40, max_split_m: float = 0.002,
                          samples: int = 400, odometry: Any = None) -> np.ndarray:
    """[T x P] for T trajectories [N x 4 x 4] (world_from_cam) of the same frames: per frame pair (i, i + gap),
    the mean squared distance [m^2] by which the trajectory's relative pose moves frame i's depth points away
    from where dense RGB-D odometry (:func:`stages.refine.odometry.dense_odometry`) between the two frames
    puts them.

    The odometry is a reference that needs no ground truth and none of the features. Started from each
    trajectory's relative pose in turn, a pair counts only where every start converged to the same answer
    (within ``max_split_m`` of point displacement) and Open3D accepted it; each trajectory is scored against
    every start's answer (the mean), so an answer that stayed nearer its own start favours none. The
    reference has its own error e: with squared distances it adds |e|^2 + 2 <x, e> to a trajectory's true
    error x, the same |e|^2 for every trajectory, so the difference between two trajectories estimates the
    difference of their true squared errors as long as e is independent of x. These gaps are wider than the
    bundle's odometry factors (1 and 2), so the reference is not one the trajectories were fitted to; but
    where depth disagrees with colour (misregistered, scaled or noisy real-like depth) the factors and the
    reference share a bias, and the trajectory that leans on the factors more looks better than it is.
    ``odometry``: an OdometryConfig (default settings); whatever its ``method``, the reference is the hybrid
    term, the one these gaps were measured with (the depth-only term loses frames where depth has holes).
    """
    from .config import OdometryConfig
    from .odometry import dense_odometry

    n = len(frames)
    pairs = spread_pairs(n, gaps, pairs_per_gap)
    if len(pairs) == 0:
        return np.zeros((len(trajectories), 0))
    config = dataclasses.replace(odometry or OdometryConfig(), method="hybrid")
    everyone = np.ones(n, dtype=bool)
    answers = []
    for world_from_cam in trajectories:
        factors = dense_odometry(frames, world_from_cam, everyone, config, pairs=pairs)
        answers.append({(int(a), int(b)): m for a, b, m in zip(factors.a, factors.b, factors.cam_b_from_cam_a)})
    columns = []
    for a, b in pairs:
        key = (int(a), int(b))
        if not all(key in answer for answer in answers):
            continue
        pixels, z = depth_grid(load_depth(frames[key[0]]), samples)
        if len(z) < 50:
            continue
        camera = Camera.from_row(frames[key[0]])
        points = camera.lift(camera.undistort_pixels(pixels), z)
        inverses = [np.linalg.inv(answer[key]) for answer in answers]
        if any(displacement_sq(points, inverses[0] @ answer[key]) > max_split_m**2 for answer in answers[1:]):
            continue
        relative = [np.linalg.inv(world_from_cam[key[1]]) @ world_from_cam[key[0]] for world_from_cam in trajectories]
        # Against every start's answer in turn: an answer that stayed nearer its own start favours no one.
        columns.append([np.mean([displacement_sq(points, inverse @ r) for inverse in inverses]) for r in relative])
    return np.array(columns, dtype=np.float64).reshape(-1, len(trajectories)).T
