"""Ratio-test correspondences from chunked top-2 nearest neighbours.

One kNN routine serves both the plain feature matching (cosine distance) and the
geometry-aware ratio test of the refinement (cosine distance + lambda * Euclidean distance
between world coordinates). The search runs without autograd in query chunks, so memory stays
at [chunk x M] (480x640 input -> 19,200 points per view); the selected distances are then
recomputed with autograd so the ratio weights stay differentiable in the features.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class MatchConfig:
    """Correspondence settings."""

    top_k: int = 500  # correspondences kept per pair, by weight
    chunk_size: int = 2048  # query points per kNN chunk
    bidirectional: bool = False  # also match j -> i and pool both directions before top-k
    mutual: bool = False  # keep only mutual nearest neighbours

    def __post_init__(self) -> None:
        if self.top_k < 1 or self.chunk_size < 1:
            raise ValueError(f"MatchConfig: top_k and chunk_size must be >= 1, got {self}")


@dataclass
class Correspondences:
    """Correspondences of P view pairs, padded to K per pair (padding has weight 0).

    pairs: [P x 2] (i, j); idx_i, idx_j: [P x K] point indices into views i and j;
    weights: [P x K] ratio-test weights in [0, 1].
    """

    pairs: torch.Tensor
    idx_i: torch.Tensor
    idx_j: torch.Tensor
    weights: torch.Tensor

    def gather_points(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """points: [N x M x 3] -> (x_i [P x K x 3], x_j [P x K x 3])"""
        xi = points[self.pairs[:, 0].unsqueeze(1), self.idx_i]
        xj = points[self.pairs[:, 1].unsqueeze(1), self.idx_j]
        return xi, xj


def _pair_distance(
    feat_q: torch.Tensor,
    feat_r: torch.Tensor,
    xyz_q: torch.Tensor | None,
    xyz_r: torch.Tensor | None,
    spatial_weight: float,
) -> torch.Tensor:
    """Joint distance for aligned rows. feat_*: [... x D], xyz_*: [... x 3] -> [...]"""
    dist = 1.0 - (feat_q * feat_r).sum(-1)
    if spatial_weight != 0.0 and xyz_q is not None and xyz_r is not None:
        dist = dist + spatial_weight * (xyz_q - xyz_r).norm(dim=-1)
    return dist


def knn_top2(
    query_feats: torch.Tensor,
    ref_feats: torch.Tensor,
    ref_valid: torch.Tensor | None = None,
    query_xyz: torch.Tensor | None = None,
    ref_xyz: torch.Tensor | None = None,
    spatial_weight: float = 0.0,
    chunk_size: int = 2048,
) -> torch.Tensor:
    """Indices of the two nearest reference points under D = D_cos + spatial_weight * ||x_q - x_r||.

    Features must be L2-normalised (D_cos = 1 - cosine). Runs without autograd.

    query_feats: [Nq x D], ref_feats: [Nr x D], ref_valid: [Nr] bool,
    query_xyz: [Nq x 3], ref_xyz: [Nr x 3] -> idx [Nq x 2] (long)
    """
    if ref_feats.shape[0] < 2:
        raise ValueError(f"knn_top2: need at least 2 reference points, got {ref_feats.shape[0]}")
    use_xyz = spatial_weight != 0.0
    if use_xyz and (query_xyz is None or ref_xyz is None):
        raise ValueError("knn_top2: spatial_weight != 0 needs query_xyz and ref_xyz")
    out = []
    with torch.no_grad():
        ref_t = ref_feats.t()
        for start in range(0, query_feats.shape[0], chunk_size):
            q = query_feats[start : start + chunk_size]
            dist = 1.0 - q @ ref_t  # [c x Nr]
            if use_xyz:
                dist = dist + spatial_weight * torch.cdist(query_xyz[start : start + chunk_size], ref_xyz)
            if ref_valid is not None:
                dist = dist.masked_fill(~ref_valid.unsqueeze(0), float("inf"))
            out.append(dist.topk(2, dim=1, largest=False).indices)
    return torch.cat(out, dim=0)


def ratio_matches(
    feats_i: torch.Tensor,
    feats_j: torch.Tensor,
    valid_i: torch.Tensor,
    valid_j: torch.Tensor,
    xyz_i: torch.Tensor | None = None,
    xyz_j: torch.Tensor | None = None,
    spatial_weight: float = 0.0,
    config: MatchConfig = MatchConfig(),
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Ratio-test matches from view i to view j, top-k by weight w = 1 - d1/d2.

    Points with invalid depth are excluded on both sides. `xyz_*` are the coordinates used in
    the spatial term (world coordinates for GART). Weights are differentiable in the features.

    feats_*: [M x D] (L2-normalised), valid_*: [M] bool, xyz_*: [M x 3]
    -> (idx_i [K], idx_j [K], weights [K]) with K = config.top_k (zero-weight padding)
    """
    k = config.top_k
    device = feats_i.device
    candidates_q, candidates_r, weights = [], [], []
    directions = [(feats_i, feats_j, valid_i, valid_j, xyz_i, xyz_j, False)]
    if config.bidirectional:
        directions.append((feats_j, feats_i, valid_j, valid_i, xyz_j, xyz_i, True))
    for fq, fr, vq, vr, xq, xr, swapped in directions:
        q_idx = vq.nonzero()[:, 0]
        if q_idx.numel() == 0 or int(vr.sum()) < 2:
            continue
        xq_sel = xq[q_idx] if xq is not None else None
        nn = knn_top2(fq[q_idx], fr, vr, xq_sel, xr, spatial_weight, config.chunk_size)  # [n x 2]
        if config.mutual:
            back = knn_top2(fr[nn[:, 0]], fq, vq, xr[nn[:, 0]] if xr is not None else None, xq,
                            spatial_weight, config.chunk_size)
            keep = back[:, 0] == q_idx
            q_idx, nn = q_idx[keep], nn[keep]
        xr1 = xr[nn[:, 0]] if xr is not None else None
        xr2 = xr[nn[:, 1]] if xr is not None else None
        d1 = _pair_distance(fq[q_idx], fr[nn[:, 0]], xq[q_idx] if xq is not None else None, xr1, spatial_weight)
        d2 = _pair_distance(fq[q_idx], fr[nn[:, 1]], xq[q_idx] if xq is not None else None, xr2, spatial_weight)
        w = (1.0 - d1.clamp_min(0.0) / d2.clamp_min(1e-8)).clamp(0.0, 1.0)
        if swapped:
            candidates_q.append(nn[:, 0])
            candidates_r.append(q_idx)
        else:
            candidates_q.append(q_idx)
            candidates_r.append(nn[:, 0])
        weights.append(w)
    if not weights:
        zeros = torch.zeros(k, dtype=torch.long, device=device)
        return zeros, zeros.clone(), torch.zeros(k, dtype=feats_i.dtype, device=device)
    idx_i = torch.cat(candidates_q)
    idx_j = torch.cat(candidates_r)
    w = torch.cat(weights)
    keep = w.detach().topk(min(k, w.numel())).indices
    idx_i, idx_j, w = idx_i[keep], idx_j[keep], w[keep]
    pad = k - w.numel()
    if pad > 0:
        idx_i = F.pad(idx_i, (0, pad))
        idx_j = F.pad(idx_j, (0, pad))
        w = F.pad(w, (0, pad))
    return idx_i, idx_j, w


def match_pairs(
    feats: torch.Tensor,
    valid: torch.Tensor,
    pairs: torch.Tensor,
    xyz: torch.Tensor | None = None,
    spatial_weight: float = 0.0,
    config: MatchConfig = MatchConfig(),
) -> Correspondences:
    """Ratio-test correspondences for every pair.

    feats: [N x M x D] (L2-normalised), valid: [N x M] bool, pairs: [P x 2] (long),
    xyz: [N x M x 3] coordinates for the spatial term (None when spatial_weight == 0)
    -> Correspondences with K = config.top_k per pair
    """
    out_i, out_j, out_w = [], [], []
    for i, j in pairs.tolist():
        xi = xyz[i] if xyz is not None else None
        xj = xyz[j] if xyz is not None else None
        a, b, w = ratio_matches(feats[i], feats[j], valid[i], valid[j], xi, xj, spatial_weight, config)
        out_i.append(a)
        out_j.append(b)
        out_w.append(w)
    return Correspondences(pairs, torch.stack(out_i), torch.stack(out_j), torch.stack(out_w))
