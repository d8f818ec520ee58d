"""Training correspondences for the keypoint descriptor, by geometry alone (no pose labels).

Pass 0 gives every registered frame a synchronized pose and every keypoint a depth-lifted 3D point. A
keypoint of frame j is moved into frame i (``cam_i_from_world @ world_from_cam_j``) and projected with
frame i's intrinsics; it is a positive of the keypoint of frame i that is its mutual nearest neighbour in
pixels within ``pixel_tol`` and whose own depth agrees within ``depth_tol``. Any frame pair can be used,
including pairs far wider than the match window, which is where the descriptor has the most to learn.

The held-aside set: every ``holdout_every``-th frame of a sequence is never used for training (no
positive and no negative comes from it); pairs of those frames ``holdout_gaps`` apart measure what the
adapted descriptor does on views it never saw.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from stages.common.feature_store import FeatureStore


@dataclass
class Positives:
    """Geometric correspondences of a set of frame pairs (rows index the feature store's arrays).

    rows_a / rows_b: [M] int64 store rows of frame i / frame j; pair: [M] int32 index into ``frame_pairs``
    [P x 2]; world: [M x 3] float32 world point of the keypoint of frame i (to keep spatial neighbours
    out of the negatives); ranges: [P x 4] int64 (first row, end row) of frame i then of frame j (all
    their keypoints, for scoring matching).
    """

    rows_a: np.ndarray
    rows_b: np.ndarray
    pair: np.ndarray
    world: np.ndarray
    frame_pairs: np.ndarray
    ranges: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.rows_a)

    @classmethod
    def empty(cls) -> Positives:
        return cls(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int32), np.zeros((0, 3), np.float32),
                   np.zeros((0, 2), np.int64), np.zeros((0, 4), np.int64))

    @classmethod
    def concat(cls, parts: list[Positives], row_offsets: list[int]) -> Positives:
        """Join the positives of several sequences whose stores are stacked (``row_offsets``: first row of each)."""
        parts_off = [(p, o) for p, o in zip(parts, row_offsets) if len(p)]
        if not parts_off:
            return cls.empty()
        pair_base = np.cumsum([0] + [len(p.frame_pairs) for p, _ in parts_off])[:-1]
        return cls(np.concatenate([p.rows_a + o for p, o in parts_off]),
                   np.concatenate([p.rows_b + o for p, o in parts_off]),
                   np.concatenate([p.pair + b for (p, _), b in zip(parts_off, pair_base)]).astype(np.int32),
                   np.concatenate([p.world for p, _ in parts_off]),
                   np.concatenate([p.frame_pairs for p, _ in parts_off]),
                   np.concatenate([p.ranges + o for p, o in parts_off]) if all(p.ranges is not None for p, _ in parts_off)
                   else None)

    def select_pairs(self, keep: np.ndarray) -> Positives:
        """The positives of the frame pairs where ``keep`` [P] is set, pairs renumbered."""
        keep = np.asarray(keep, dtype=bool)
        new_id = np.cumsum(keep) - 1
        rows = keep[self.pair]
        return Positives(self.rows_a[rows], self.rows_b[rows], new_id[self.pair[rows]].astype(np.int32),
                         self.world[rows], self.frame_pairs[keep], None if self.ranges is None else self.ranges[keep])


def held_aside_frames(num_frames: int, every: int) -> np.ndarray:
    """[N] bool: frames never used for training (every ``every``-th, starting at ``every // 2``)."""
    held = np.zeros(num_frames, dtype=bool)
    if every >= 2:
        held[every // 2:: every] = True
    return held


def holdout_pairs(usable: np.ndarray, every: int, gaps: tuple[int, ...], max_pairs: int) -> np.ndarray:
    """Pairs (i, i + g) of usable held-aside frames for each g of ``gaps`` -> [P x 2] int64, at most
    ``max_pairs`` spread evenly over the sequence (deterministic)."""
    held = held_aside_frames(len(usable), every) & usable
    idx = np.flatnonzero(held)
    out = [np.stack([idx[held_at(idx + g, held)], idx[held_at(idx + g, held)] + g], 1) for g in gaps]
    pairs = np.concatenate(out) if out else np.zeros((0, 2), np.int64)
    if len(pairs) > max_pairs:
        pairs = pairs[np.unique(np.linspace(0, len(pairs) - 1, max_pairs).round().astype(int))]
    return pairs.astype(np.int64).reshape(-1, 2)


def held_at(frames: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """[F] bool: which of ``frames`` are inside the sequence and set in ``mask`` [N]."""
    inside = frames < len(mask)
    return inside & mask[np.minimum(frames, len(mask) - 1)]


def training_pairs(usable: np.ndarray, every: int, gaps: tuple[int, ...], max_pairs: int, seed: int) -> np.ndarray:
    """Frame pairs (i, i + g), g in ``gaps``, of usable frames that are not held aside -> [P x 2] int64;
    a seeded sample of at most ``max_pairs`` (in (i, j) order)."""
    train = usable & ~held_aside_frames(len(usable), every)
    idx = np.flatnonzero(train)
    parts = [np.stack([idx[held_at(idx + g, train)], idx[held_at(idx + g, train)] + g], 1) for g in gaps]
    pairs = np.concatenate(parts) if parts else np.zeros((0, 2), np.int64)
    if len(pairs) > max_pairs:
        pick = np.random.default_rng(seed).choice(len(pairs), size=max_pairs, replace=False)
        pairs = pairs[np.sort(pick)]
    return pairs.astype(np.int64).reshape(-1, 2)


def project(points: np.ndarray, intrinsics: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points [K x 3] and (fx, fy, cx, cy) -> (pixels [K x 2], depth [K])."""
    z = points[:, 2]
    safe = np.where(z > 1e-6, z, 1.0)
    uv = np.stack([intrinsics[0] * points[:, 0] / safe + intrinsics[2], intrinsics[1] * points[:, 1] / safe + intrinsics[3]], 1)
    return uv, z


def pair_correspondences(kp_i: np.ndarray, pts_i: np.ndarray, pts_j: np.ndarray, cam_i_from_cam_j: np.ndarray,
                         intrinsics_i: np.ndarray, pixel_tol: float, depth_tol: float) -> np.ndarray:
    """Mutual nearest neighbours by geometry between two frames.

    kp_i: [Ki x 2] pixels of frame i, pts_i: [Ki x 3] its camera-frame points, pts_j: [Kj x 3] frame j's;
    cam_i_from_cam_j: [4 x 4]; intrinsics_i: (fx, fy, cx, cy). A keypoint of j projected into i matches
    the nearest keypoint of i within ``pixel_tol`` px if that one's nearest projected keypoint is it and
    their depths differ by less than ``depth_tol`` (relative).
    -> [M x 2] int64 (index in frame i, index in frame j)
    """
    if len(kp_i) == 0 or len(pts_j) == 0:
        return np.zeros((0, 2), np.int64)
    moved = pts_j.astype(np.float64) @ cam_i_from_cam_j[:3, :3].T + cam_i_from_cam_j[:3, 3]
    uv, z = project(moved, intrinsics_i)
    j_idx = np.flatnonzero(z > 1e-3)
    if len(j_idx) == 0:
        return np.zeros((0, 2), np.int64)
    d, best_i = cKDTree(np.asarray(kp_i, np.float64)).query(uv[j_idx], k=1, distance_upper_bound=pixel_tol)
    close = np.isfinite(d)
    j_idx, best_i = j_idx[close], best_i[close]
    if len(j_idx) == 0:
        return np.zeros((0, 2), np.int64)
    # Mutual: the keypoint of i must have this projected keypoint as its own nearest one.
    _, back = cKDTree(uv[j_idx]).query(np.asarray(kp_i, np.float64)[best_i], k=1)
    ok = back == np.arange(len(j_idx))
    zi = pts_i[best_i, 2].astype(np.float64)
    ok &= np.abs(z[j_idx] - zi) <= depth_tol * np.maximum(zi, 1e-6)
    best_i, j_idx = best_i[ok], j_idx[ok]
    return np.stack([best_i, j_idx], 1).astype(np.int64)


def geometric_positives(store: FeatureStore, world_from_cam: np.ndarray, intrinsics: np.ndarray, frame_pairs: np.ndarray,
                        pixel_tol: float, depth_tol: float, min_per_pair: int, max_per_pair: int, seed: int) -> Positives:
    """Positives of every frame pair [P x 2] from the poses [N x 4 x 4] (world_from_cam) and intrinsics [N x 4].

    Pairs with fewer than ``min_per_pair`` correspondences are dropped (their poses or overlap are not to
    be trusted); at most ``max_per_pair`` are kept per pair (a seeded sample).
    """
    rng = np.random.default_rng(seed)
    rows_a, rows_b, pair_ids, world, kept, ranges = [], [], [], [], [], []
    for i, j in np.asarray(frame_pairs, dtype=np.int64).reshape(-1, 2):
        kp_i, pts_i, pts_j = store.frame_keypoints(i), store.frame_points(i), store.frame_points(j)
        rel = np.linalg.inv(world_from_cam[i]) @ world_from_cam[j]
        corr = pair_correspondences(kp_i, pts_i, pts_j, rel, intrinsics[i], pixel_tol, depth_tol)
        if len(corr) < min_per_pair:
            continue
        if len(corr) > max_per_pair:
            corr = corr[np.sort(rng.choice(len(corr), size=max_per_pair, replace=False))]
        k = len(kept)
        kept.append((i, j))
        oi, oj = int(store.offsets[i]), int(store.offsets[j])
        ranges.append((oi, oi + int(store.counts[i]), oj, oj + int(store.counts[j])))
        rows_a.append(int(store.offsets[i]) + corr[:, 0])
        rows_b.append(int(store.offsets[j]) + corr[:, 1])
        pair_ids.append(np.full(len(corr), k, np.int32))
        pts = pts_i[corr[:, 0]].astype(np.float64)
        world.append((pts @ world_from_cam[i][:3, :3].T + world_from_cam[i][:3, 3]).astype(np.float32))
    if not kept:
        return Positives.empty()
    return Positives(np.concatenate(rows_a), np.concatenate(rows_b), np.concatenate(pair_ids), np.concatenate(world),
                     np.array(kept, dtype=np.int64), np.array(ranges, dtype=np.int64))
