"""Ratio-test matching of keypoint sets of varying size (e.g. SIFT), batched over pairs.

Pairs are sorted by size and grouped into chunks whose padded distance tensor
[B x Ka x Kb] stays below `max_batch_elements`; a pair too large for that alone is processed in
row slices (the mutual check keeps a running column minimum). Padding rows and columns get an
infinite distance, so a pair's matches do not depend on which chunk it falls into. Not
differentiable (the dense matcher in correspondence.py is).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import torch

logger = logging.getLogger("syncpose.syncmatch")


@dataclass(frozen=True)
class RaggedMatchConfig:
    """Ragged matcher settings."""

    ratio: float = 0.85  # keep a match when d1/d2 < ratio (cosine distances d = 1 - f.g)
    mutual: bool = True  # keep only mutual nearest neighbours
    top_k: int = 1000  # at most this many matches per pair, best weight first
    spatial_weight: float = 0.0  # lambda: D = D_cos + lambda * ||x_a - x_b|| (GART on world coordinates)
    max_batch_elements: int = 2**25  # bound on B*Ka*Kb per batched matmul chunk

    def __post_init__(self) -> None:
        if not 0.0 < self.ratio <= 1.0:
            raise ValueError(f"RaggedMatchConfig.ratio must be in (0, 1], got {self.ratio}")
        if self.top_k < 1 or self.max_batch_elements < 1:
            raise ValueError(f"RaggedMatchConfig: top_k and max_batch_elements must be >= 1, got {self}")
        if self.spatial_weight < 0:
            raise ValueError(f"RaggedMatchConfig.spatial_weight must be >= 0, got {self.spatial_weight}")


@dataclass
class RaggedMatches:
    """Matches of P pairs, padded to K per pair (padding: index 0, weight 0), best weight first.

    idx_a, idx_b: [P x K] long, indices into frame a's / frame b's keypoints;
    weights: [P x K] float32, w = 1 - d1/d2 in [0, 1]; counts: [P] long, real matches per pair.
    """

    idx_a: torch.Tensor
    idx_b: torch.Tensor
    weights: torch.Tensor
    counts: torch.Tensor

    @property
    def valid(self) -> torch.Tensor:
        """[P x K] bool, True for real matches."""
        k = torch.arange(self.idx_a.shape[1], device=self.counts.device)
        return k[None, :] < self.counts[:, None]

    def gather(
        self, values_a: Sequence[torch.Tensor], values_b: Sequence[torch.Tensor]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-keypoint values (e.g. camera-frame points) at the matches, zeros at padding.

        values_a[p]: [Ka_p x C], values_b[p]: [Kb_p x C] -> ([P x K x C], [P x K x C])
        """
        p, k = self.idx_a.shape
        if len(values_a) != p or len(values_b) != p:
            raise ValueError(f"RaggedMatches.gather: need {p} value sets per side, "
                             f"got {len(values_a)} and {len(values_b)}")
        if p == 0:
            return torch.zeros(0, k, 0), torch.zeros(0, k, 0)
        out = []
        for values, idx in ((values_a, self.idx_a), (values_b, self.idx_b)):
            rows = []
            for q in range(p):
                n = int(self.counts[q])
                row = values[q].new_zeros(k, values[q].shape[-1])
                if n:
                    row[:n] = values[q][idx[q, :n].to(values[q].device)]
                rows.append(row)
            out.append(torch.stack(rows))
        return out[0], out[1]


def _check_inputs(
    desc_a: Sequence[torch.Tensor], desc_b: Sequence[torch.Tensor],
    xyz_a: Sequence[torch.Tensor] | None, xyz_b: Sequence[torch.Tensor] | None, spatial: bool,
) -> None:
    if len(desc_a) != len(desc_b):
        raise ValueError(f"match_ragged: {len(desc_a)} descriptor sets for side a but {len(desc_b)} for side b")
    if spatial and (xyz_a is None or xyz_b is None):
        raise ValueError("match_ragged: spatial_weight > 0 needs xyz_a and xyz_b")
    for p, (da, db) in enumerate(zip(desc_a, desc_b)):
        if da.ndim != 2 or db.ndim != 2 or da.shape[1] != db.shape[1]:
            raise ValueError(f"match_ragged: pair {p}: descriptors must be [Ka x D] and [Kb x D], got "
                             f"{tuple(da.shape)} and {tuple(db.shape)}")
        if spatial:
            for side, xyz, d in (("a", xyz_a[p], da), ("b", xyz_b[p], db)):
                if xyz.shape != (d.shape[0], 3):
                    raise ValueError(f"match_ragged: pair {p}: xyz_{side} must be [{d.shape[0]} x 3], "
                                     f"got {tuple(xyz.shape)}")


def _pad(tensors: list[torch.Tensor], rows: int, device: torch.device) -> torch.Tensor:
    """[T_q x C] tensors -> [Q x rows x C] float32, zero-padded (one native call, no Python row loop)."""
    out = torch.nn.utils.rnn.pad_sequence([t.to(device=device, dtype=torch.float32) for t in tensors], batch_first=True)
    if out.shape[1] < rows:
        out = torch.nn.functional.pad(out, (0, 0, 0, rows - out.shape[1]))
    return out


def _chunks(sizes: list[tuple[int, int]], order: list[int], limit: int) -> list[list[int]]:
    """Greedy groups of pairs (in `order`) whose padded B * Ka * Kb stays <= limit (>= 1 pair each)."""
    groups: list[list[int]] = []
    current: list[int] = []
    ka = kb = 0
    for p in order:
        na, nb = max(ka, sizes[p][0]), max(kb, sizes[p][1])
        if current and (len(current) + 1) * na * nb > limit:
            groups.append(current)
            current, na, nb = [], sizes[p][0], sizes[p][1]
        current.append(p)
        ka, kb = na, nb
    if current:
        groups.append(current)
    return groups


def _match_chunk(
    fa: torch.Tensor, fb: torch.Tensor, va: torch.Tensor, vb: torch.Tensor,
    xa: torch.Tensor | None, xb: torch.Tensor | None, config: RaggedMatchConfig,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """fa: [B x Ka x D], fb: [B x Kb x D], va: [B x Ka], vb: [B x Kb] bool, xa/xb: [B x K x 3]
    -> (nearest index in b [B x Ka], weight [B x Ka] (0 = rejected), accepted [B x Ka] bool)"""
    batch, ka, _ = fa.shape
    kb = fb.shape[1]
    rows = max(1, config.max_batch_elements // max(1, batch * kb))
    ones = torch.ones(1, 1, 1, device=fa.device)
    d12, nn = [], []
    col_min = torch.full((batch, kb), float("inf"), device=fa.device)
    col_arg = torch.zeros(batch, kb, dtype=torch.long, device=fa.device)
    for start in range(0, ka, rows):
        stop = min(ka, start + rows)
        dist = torch.baddbmm(ones, fa[:, start:stop], fb.transpose(1, 2), alpha=-1.0)  # 1 - f.g: [B x r x Kb]
        if xa is not None and xb is not None:
            dist.add_(torch.cdist(xa[:, start:stop], xb), alpha=config.spatial_weight)
        dist.masked_fill_(~(vb[:, None, :] & va[:, start:stop, None]), float("inf"))
        top = dist.topk(2, dim=2, largest=False)
        d12.append(top.values)
        nn.append(top.indices)
        if config.mutual:
            m, arg = dist.min(dim=1)  # first row index on ties, as one full argmin would
            better = m < col_min
            col_min = torch.where(better, m, col_min)
            col_arg = torch.where(better, arg + start, col_arg)
    d12_t, nn_t = torch.cat(d12, 1), torch.cat(nn, 1)
    d1, d2 = d12_t[..., 0].clamp_min(0.0), d12_t[..., 1].clamp_min(0.0)
    # Both nearest distances ~0: an exact duplicate, as ambiguous as it gets.
    ratio = torch.where(d2 > 1e-12, d1 / d2.clamp_min(1e-12), torch.ones_like(d1))
    accepted = va & torch.isfinite(d2) & (ratio < config.ratio)
    if config.mutual:
        back = torch.gather(col_arg, 1, nn_t[..., 0])
        accepted &= back == torch.arange(ka, device=fa.device)[None, :]
    weight = torch.where(accepted, (1.0 - ratio).clamp(0.0, 1.0), torch.zeros_like(ratio))
    return nn_t[..., 0], weight, accepted


@torch.no_grad()
def match_ragged(
    desc_a: Sequence[torch.Tensor],
    desc_b: Sequence[torch.Tensor],
    xyz_a: Sequence[torch.Tensor] | None = None,
    xyz_b: Sequence[torch.Tensor] | None = None,
    config: RaggedMatchConfig = RaggedMatchConfig(),
) -> RaggedMatches:
    """Mutual ratio-test matches a -> b for P pairs of keypoint sets of any sizes.

    For each keypoint of a, its two nearest keypoints of b under D = D_cos + lambda * ||x_a - x_b||
    give w = 1 - d1/d2; a match is kept when d1/d2 < ratio and (if mutual) a is also the nearest
    of its match among a's keypoints. `xyz_*` are the coordinates of the spatial term (world
    coordinates for GART); they are centred per pair before the distances, so large world
    coordinates keep float32 precision. Pairs with fewer than 2 keypoints on either side get no
    matches. Runs on the device of desc_a[0], in float32.

    desc_a[p]: [Ka_p x D] and desc_b[p]: [Kb_p x D] L2-normalised (float16/32),
    xyz_a[p]: [Ka_p x 3], xyz_b[p]: [Kb_p x 3] (only used when spatial_weight > 0)
    -> RaggedMatches with idx_a, idx_b, weights [P x K] and counts [P], K = max count (>= 1)
    """
    spatial = config.spatial_weight > 0
    _check_inputs(desc_a, desc_b, xyz_a, xyz_b, spatial)
    num = len(desc_a)
    device = desc_a[0].device if num else torch.device("cpu")
    sizes = [(int(da.shape[0]), int(db.shape[0])) for da, db in zip(desc_a, desc_b)]
    usable = [p for p in range(num) if min(sizes[p]) >= 2]
    usable.sort(key=lambda p: (-sizes[p][0] * sizes[p][1], p))  # similar sizes share a chunk
    k_max = config.top_k
    best_a = torch.zeros(num, k_max, dtype=torch.long, device=device)
    best_b = torch.zeros(num, k_max, dtype=torch.long, device=device)
    best_w = torch.zeros(num, k_max, dtype=torch.float32, device=device)
    counts = torch.zeros(num, dtype=torch.long, device=device)
    for group in _chunks(sizes, usable, config.max_batch_elements):
        ka = max(sizes[p][0] for p in group)
        kb = max(sizes[p][1] for p in group)
        fa = _pad([desc_a[p] for p in group], ka, device)
        fb = _pad([desc_b[p] for p in group], kb, device)
        size_a = torch.tensor([sizes[p][0] for p in group], device=device)
        size_b = torch.tensor([sizes[p][1] for p in group], device=device)
        va = torch.arange(ka, device=device)[None, :] < size_a[:, None]  # [B x Ka] real keypoints
        vb = torch.arange(kb, device=device)[None, :] < size_b[:, None]
        xa = xb = None
        if spatial:
            centre = [xyz_a[p].double().mean(0) for p in group]
            xa = _pad([(xyz_a[p].double() - c) for p, c in zip(group, centre)], ka, device)
            xb = _pad([(xyz_b[p].double() - c) for p, c in zip(group, centre)], kb, device)
        nn, weight, accepted = _match_chunk(fa, fb, va, vb, xa, xb, config)
        keep = min(k_max, ka)
        # Rejected entries sort last (-1), ties in weight keep the lower query index first.
        score = torch.where(accepted, weight, torch.full_like(weight, -1.0))
        order = torch.sort(score, dim=1, descending=True, stable=True).indices[:, :keep]
        rows = torch.tensor(group, device=device)
        n_acc = accepted.sum(1).clamp_max(keep)
        slot = torch.arange(keep, device=device)[None, :] < n_acc[:, None]
        best_a[rows, :keep] = torch.where(slot, order, torch.zeros_like(order))
        best_b[rows, :keep] = torch.where(slot, torch.gather(nn, 1, order), torch.zeros_like(order))
        best_w[rows, :keep] = torch.where(slot, torch.gather(weight, 1, order), torch.zeros_like(weight[:, :keep]))
        counts[rows] = n_acc
    k = max(1, int(counts.max())) if num else 1
    logger.debug("ragged matching: %d pairs, %d usable, max %d matches", num, len(usable), k)
    return RaggedMatches(best_a[:, :k].contiguous(), best_b[:, :k].contiguous(), best_w[:, :k].contiguous(), counts)
