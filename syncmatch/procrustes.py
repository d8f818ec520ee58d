"""Weighted Procrustes (weighted Kabsch/Umeyama without scale)."""

from __future__ import annotations

import torch

from .geometry import make_transform


def weighted_procrustes(
    source: torch.Tensor,
    target: torch.Tensor,
    weights: torch.Tensor,
    eps: float = 1e-9,
) -> torch.Tensor:
    """Rigid transform minimising sum_k w_k ||target_k - (R source_k + t)||^2.

    Computed in float64; reflection-safe (det fixed to +1); differentiable in the weights
    and the points. Rows whose weights are all zero give the identity-like least-squares
    fallback of a uniform weighting (never NaN).

    source: [B x K x 3], target: [B x K x 3], weights: [B x K] (>= 0)
    -> target_from_source: [B x 4 x 4] (float64)
    """
    if source.shape != target.shape or source.shape[-1] != 3:
        raise ValueError(f"source {tuple(source.shape)} and target {tuple(target.shape)} must both be [B x K x 3]")
    if weights.shape != source.shape[:-1]:
        raise ValueError(f"weights {tuple(weights.shape)} must be [B x K] matching points {tuple(source.shape)}")
    src = source.double()
    tgt = target.double()
    w = weights.double().clamp_min(0.0)
    total = w.sum(-1, keepdim=True)
    uniform = torch.full_like(w, 1.0 / w.shape[-1])
    w = torch.where(total > eps, w / total.clamp_min(eps), uniform)  # [B x K], sums to 1

    src_mean = (w.unsqueeze(-1) * src).sum(-2)  # [B x 3]
    tgt_mean = (w.unsqueeze(-1) * tgt).sum(-2)
    src_c = src - src_mean.unsqueeze(-2)
    tgt_c = tgt - tgt_mean.unsqueeze(-2)
    cov = (w.unsqueeze(-1) * tgt_c).transpose(-1, -2) @ src_c  # [B x 3 x 3] = sum w t s^T
    # A tiny isotropic term keeps the SVD gradient finite for degenerate (collinear) sets.
    cov = cov + eps * torch.eye(3, dtype=cov.dtype, device=cov.device)
    u, _, vh = torch.linalg.svd(cov)
    det = torch.det(u @ vh)
    fix = torch.ones_like(src_mean)
    fix[:, 2] = torch.where(det < 0, -torch.ones_like(det), torch.ones_like(det))
    rot = u @ torch.diag_embed(fix) @ vh
    trans = tgt_mean - (rot @ src_mean.unsqueeze(-1))[..., 0]
    return make_transform(rot, trans)
