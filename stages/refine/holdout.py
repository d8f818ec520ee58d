"""A ground-truth-free check of poses on tracks held aside from the bundle adjustment.

For each held-aside track, an observation with sensor depth is lifted to 3D in its own camera, moved to
the world with its frame's pose and reprojected into another frame of the same track; the error is the
pixel distance to that frame's observation. No triangulation and no ground truth: the check measures
how well the poses agree with pixels and depth the refinement never saw. Its median over observation
pairs goes down when poses improve. It cannot see a scale error that the depth itself carries (a
uniformly scaled depth map and trajectory reproject exactly).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .bundle import lift
from .rolling_shutter import RollingShutter, observation_cameras
from .tracks import Tracks


def _observations_by_track(held: Tracks, pixels: Callable[[np.ndarray, np.ndarray], np.ndarray]
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Observations sorted by (track, frame) -> (order [O], frame [O] int64, track [O], pixels [O x 2])."""
    sort = np.lexsort((held.frame, held.track))
    uv = np.asarray(pixels(held.frame[sort], held.keypoint[sort]), dtype=np.float64)
    return sort, held.frame[sort].astype(np.int64), held.track[sort], uv


def split_holdout(tracks: Tracks, fraction: float = 0.15, seed: int = 0) -> tuple[Tracks, Tracks]:
    """Hold aside round(fraction * T) whole tracks, chosen at random (seeded); at least one when
    fraction > 0 and there are two or more tracks.

    Returns:
        (kept, held): both renumbered 0..T'-1, in their old order.
    """
    if not 0.0 <= fraction < 1.0:
        raise ValueError(f"fraction must be in [0, 1), got {fraction}")
    num = tracks.num_tracks
    count = int(round(fraction * num))
    if fraction > 0 and num >= 2:
        count = min(max(count, 1), num - 1)
    held = np.zeros(num, dtype=bool)
    if count:
        held[np.random.default_rng(seed).choice(num, size=count, replace=False)] = True
    return tracks.select(~held), tracks.select(held)


def holdout_error(
    world_from_cam: np.ndarray,
    intrinsics: np.ndarray,
    held: Tracks,
    pixels: Callable[[np.ndarray, np.ndarray], np.ndarray],
    depths: Callable[[np.ndarray, np.ndarray], np.ndarray],
    max_offset: int = 8,
    shutter: RollingShutter | None = None,
) -> float:
    """Median reprojection error (px) of depth-lifted held-aside observations into other frames of their track.

    Args:
        world_from_cam: [N x 4 x 4] poses to score; intrinsics: [N x 4] (fx, fy, cx, cy).
        held: the held-aside tracks (from :func:`split_holdout`).
        pixels, depths: as for :func:`~stages.refine.bundle.bundle_adjust` (depth 0 = none).
        max_offset: pair each observation with the next ``max_offset`` observations of its track (in
            frame order), in both directions, so long tracks cost O(length), not O(length^2).
        shutter: a rolling shutter (velocities of these poses, readout): each pixel seen from its row's camera.

    Returns:
        The median over ordered pairs (a, b) where a has depth; a point behind camera b counts as an
        infinite error. NaN when there is no such pair (then no comparison can prefer either poses).
    """
    world_from_cam = np.asarray(world_from_cam, dtype=np.float64)
    intrinsics = np.asarray(intrinsics, dtype=np.float64)
    if len(held) == 0:
        return float("nan")
    sort, frame, track, uv = _observations_by_track(held, pixels)
    z = np.asarray(depths(held.frame[sort], held.keypoint[sort]), dtype=np.float64)
    z = np.where(np.isfinite(z) & (z > 0), z, 0.0)

    src, dst = [], []
    for d in range(1, max_offset + 1):
        i = np.arange(len(track) - d)
        same = track[i] == track[i + d]
        src += [i[same], i[same] + d]
        dst += [i[same] + d, i[same]]
    a, b = np.concatenate(src), np.concatenate(dst)
    ok = (z[a] > 0) & np.all(np.isfinite(uv[a]), 1) & np.all(np.isfinite(uv[b]), 1)
    a, b = a[ok], b[ok]
    if len(a) == 0:
        return float("nan")

    cam_a = lift(uv[a], z[a], intrinsics[frame[a]])
    if shutter is None:
        pa, pb = world_from_cam[frame[a]], world_from_cam[frame[b]]
    else:
        cams = np.linalg.inv(observation_cameras(np.linalg.inv(world_from_cam), frame, uv[:, 1], shutter))
        pa, pb = cams[a], cams[b]
    world = np.einsum("oij,oj->oi", pa[:, :3, :3], cam_a) + pa[:, :3, 3]
    # cam_from_world of b applied to world points: R^T (X - t).
    cam_b = np.einsum("oji,oj->oi", pb[:, :3, :3], world - pb[:, :3, 3])
    k = intrinsics[frame[b]]
    in_front = cam_b[:, 2] > 1e-6
    zb = np.where(in_front, cam_b[:, 2], 1.0)
    proj = np.stack([k[:, 0] * cam_b[:, 0] / zb + k[:, 2], k[:, 1] * cam_b[:, 1] / zb + k[:, 3]], 1)
    err = np.where(in_front, np.linalg.norm(proj - uv[b], axis=1), np.inf)
    return float(np.median(err))


def holdout_triangulation_error(
    world_from_cam: np.ndarray,
    intrinsics: np.ndarray,
    held: Tracks,
    pixels: Callable[[np.ndarray, np.ndarray], np.ndarray],
    max_length: int = 12,
    shutter: RollingShutter | None = None,
) -> float:
    """Median reprojection error (px) of held-aside tracks triangulated from their pixels alone.

    Each held track (its first ``max_length`` observations) is triangulated by linear least squares
    (DLT) from the poses being scored, then reprojected into its frames. No depth enters, so the check
    does not share the depth sensor's bias with the registration it judges; it cannot see scale.
    NaN when no track has two observations. Tracks are batched by length (one SVD call per length). With a
    rolling ``shutter`` each pixel is seen from its row's camera.
    """
    world_from_cam = np.asarray(world_from_cam, dtype=np.float64)
    intrinsics = np.asarray(intrinsics, dtype=np.float64)
    if len(held) == 0:
        return float("nan")
    _, frame, track, uv = _observations_by_track(held, pixels)
    starts = np.flatnonzero(np.r_[True, track[1:] != track[:-1]])
    lengths = np.diff(np.r_[starts, len(track)])
    cam_from_world = np.linalg.inv(world_from_cam)
    k = np.zeros((len(intrinsics), 3, 3))
    k[:, 0, 0], k[:, 1, 1], k[:, 0, 2], k[:, 1, 2], k[:, 2, 2] = (intrinsics[:, 0], intrinsics[:, 1], intrinsics[:, 2],
                                                                  intrinsics[:, 3], 1.0)
    if shutter is None:
        projection = (k @ cam_from_world[:, :3, :])[frame]  # [O x 3 x 4]
    else:
        projection = k[frame] @ observation_cameras(cam_from_world, frame, uv[:, 1], shutter)[:, :3, :]
    errors = []
    for length in np.unique(np.minimum(lengths, max_length)):
        if length < 2:
            continue
        chosen = starts[np.minimum(lengths, max_length) == length]
        idx = chosen[:, None] + np.arange(length)[None, :]  # [T x L]
        p = projection[idx]  # [T x L x 3 x 4]
        x = uv[idx]  # [T x L x 2]
        rows = np.concatenate([x[..., 0:1] * p[..., 2, :] - p[..., 0, :], x[..., 1:2] * p[..., 2, :] - p[..., 1, :]], axis=1)
        _, _, vt = np.linalg.svd(rows)
        point = vt[:, -1, :]  # [T x 4] homogeneous
        proj = np.einsum("tlij,tj->tli", p, point)
        depth = proj[..., 2]
        ok = np.abs(depth) > 1e-12
        err = np.linalg.norm(proj[..., :2] / np.where(ok, depth, 1.0)[..., None] - x, axis=-1)
        in_front = (depth * np.sign(point[:, 3:4])) > 0
        errors.append(np.where(ok & in_front, err, np.inf).ravel())
    if not errors:
        return float("nan")
    return float(np.median(np.concatenate(errors)))
