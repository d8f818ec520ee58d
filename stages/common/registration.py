"""Pairwise registration of frames from a feature store: ratio-test matches -> WP-RANSAC -> a verdict.

Shared by the match stage (first registration of candidate pairs) and the sync stage (pose-based loop
candidates and the geometry-aware re-matching, GART, with world coordinates from the synchronized poses).
Pairs are processed in batches: one batched matcher call and one batched WP-RANSAC per batch.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

import syncmatch

from .feature_store import FeatureStore
from .registration_config import RegistrationConfig  # defined there (no torch); re-exported


@dataclass
class PairRegistration:
    """The outcome for one pair (i < j): ``cam_i_from_cam_j`` and ``matches`` [M x 2] inlier keypoint indices."""

    i: int
    j: int
    cam_i_from_cam_j: np.ndarray
    num_matches: int
    num_inliers: int
    inlier_ratio: float
    residual_m: float | None
    confidence: float
    accepted: bool
    reason: str | None
    matches: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int32))
    method: str = "features"  # or "geometric" (stages.match.geometric)


def register_pairs(
    store: FeatureStore,
    pairs: np.ndarray,
    config: RegistrationConfig,
    world_from_cam: np.ndarray | None = None,
    spatial_weight: float = 0.0,
    seed: int = 0,
) -> list[PairRegistration]:
    """Register every pair (i, j) of ``pairs`` [P x 2]; with ``world_from_cam`` [N x 4 x 4] and a positive
    ``spatial_weight`` the matching adds lambda * ||x_i - x_j|| on world coordinates (GART)."""
    out: list[PairRegistration] = []
    generator = torch.Generator().manual_seed(seed)
    for start in range(0, len(pairs), config.batch_pairs):
        out.extend(_register_batch(store, pairs[start: start + config.batch_pairs], config, world_from_cam,
                                   spatial_weight, generator))
    return out


def _tensor(array: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.array(array, dtype=np.float32))  # a copy: store arrays are read-only maps


def _register_batch(store: FeatureStore, pairs: np.ndarray, config: RegistrationConfig,
                    world_from_cam: np.ndarray | None, spatial_weight: float,
                    generator: torch.Generator) -> list[PairRegistration]:
    frames = sorted({int(f) for f in pairs.reshape(-1)})
    desc = {f: _tensor(store.frame_descriptors(f)) for f in frames}
    pts = {f: _tensor(store.frame_points(f)) for f in frames}
    xyz_a = xyz_b = None
    use_world = world_from_cam is not None and spatial_weight > 0
    if use_world:
        world = {f: syncmatch.transform_points(torch.from_numpy(world_from_cam[f]).float(), pts[f]) for f in frames}
        xyz_a = [world[int(i)] for i, _ in pairs]
        xyz_b = [world[int(j)] for _, j in pairs]
    matches = syncmatch.match_ragged([desc[int(i)] for i, _ in pairs], [desc[int(j)] for _, j in pairs], xyz_a, xyz_b,
                           config.matching(spatial_weight if use_world else 0.0))
    k = matches.weights.shape[1]
    src = torch.zeros(len(pairs), k, 3)
    tgt = torch.zeros(len(pairs), k, 3)
    for p, (i, j) in enumerate(pairs):
        n = int(matches.counts[p])
        if n:
            tgt[p, :n] = pts[int(i)][matches.idx_a[p, :n]]
            src[p, :n] = pts[int(j)][matches.idx_b[p, :n]]
    result = syncmatch.wp_ransac_inliers(src, tgt, matches.weights, config.ransac(), config.inliers(), generator)
    out = []
    for p, (i, j) in enumerate(pairs):
        n = int(matches.counts[p])
        inl = result.inliers[p, :n]
        count = int(inl.sum())
        ratio = count / n if n else 0.0
        residual = float(result.residual[p]) if count else None
        transform = result.transform[p].numpy()
        reason = None
        if n < config.min_inliers:
            reason = f"{n} matches"
        elif count < config.min_inliers:
            reason = f"{count} inliers"
        elif ratio < config.min_inlier_ratio:
            reason = f"inlier ratio {ratio:.2f}"
        elif residual is not None and residual > config.max_residual_m:
            reason = f"residual {residual:.3f} m"
        elif not np.isfinite(transform).all():
            reason = "non-finite transform"
        weight = float(matches.weights[p, :n][inl].sum()) if count else 0.0
        accepted = reason is None
        idx = torch.stack([matches.idx_a[p, :n][inl], matches.idx_b[p, :n][inl]], dim=1).numpy().astype(np.int32)
        out.append(PairRegistration(
            i=int(i), j=int(j), cam_i_from_cam_j=transform if np.isfinite(transform).all() else np.eye(4),
            num_matches=n, num_inliers=count, inlier_ratio=ratio, residual_m=residual,
            confidence=min(1.0, weight / config.full_confidence_weight) if accepted else 0.0,
            accepted=accepted, reason=reason, matches=idx if accepted else np.zeros((0, 2), np.int32)))
    return out


def pair_rows(registrations: list[PairRegistration], sequence: str, kinds: list[str], step: str, pass_: int,
              match_offsets: list[int]) -> list[dict]:
    """Rows of the pairs manifest for ``registrations`` (one kind per pair; offsets into the matches file)."""
    rows = []
    for reg, kind, offset in zip(registrations, kinds, match_offsets):
        rows.append({
            "sequence": sequence, "i": reg.i, "j": reg.j, "cam_i_from_cam_j": reg.cam_i_from_cam_j.reshape(16).tolist(),
            "kind": kind, "method": reg.method, "step": step, "pass": pass_, "num_matches": reg.num_matches,
            "num_inliers": reg.num_inliers, "inlier_ratio": reg.inlier_ratio, "residual_m": reg.residual_m,
            "confidence": reg.confidence, "accepted": reg.accepted, "reason": reg.reason,
            "match_offset": offset, "match_count": len(reg.matches),
        })
    return rows
