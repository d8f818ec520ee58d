"""WP-RANSAC: weighted subset sampling + soft-inlier scoring + differentiable final fit."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .procrustes import weighted_procrustes


@dataclass(frozen=True)
class RansacConfig:
    """WP-RANSAC settings (defaults: the reference's test-time setting)."""

    num_hypotheses: int = 512
    subset_size: int = 5
    inlier_scale: float = 0.05  # metres; soft inlier score exp(-residual / scale)
    # Second round: resample subsets around the best first-round hypotheses (0 disables it).
    second_round_hypotheses: int = 1024
    second_round_seeds: int = 8  # how many top hypotheses seed the second round
    pairs_per_batch: int = 32  # pairs scored together (memory ~ pairs x hypotheses x K)

    def __post_init__(self) -> None:
        if self.num_hypotheses < 1 or self.subset_size < 3:
            raise ValueError(f"RansacConfig: need num_hypotheses >= 1 and subset_size >= 3, got {self}")
        if self.inlier_scale <= 0:
            raise ValueError(f"RansacConfig.inlier_scale must be > 0, got {self.inlier_scale}")


TRAIN_RANSAC = RansacConfig(num_hypotheses=128, second_round_hypotheses=0)


def soft_inlier_scores(
    transforms: torch.Tensor, source: torch.Tensor, target: torch.Tensor, scale: float
) -> torch.Tensor:
    """Per-correspondence soft inlier score exp(-||T s - t|| / scale) for many hypotheses.

    transforms: [B x H x 4 x 4], source/target: [B x K x 3] -> scores [B x H x K] (dtype of transforms)
    """
    # float32 is ample for residuals compared with a centimetre-level scale, and twice as fast.
    tf = transforms.float()
    moved = source.float().unsqueeze(1) @ tf[..., :3, :3].transpose(-1, -2) + tf[..., None, :3, 3]
    residual = (moved - target.float().unsqueeze(1)).norm(dim=-1)
    return torch.exp(-residual / scale).to(transforms.dtype)


def _sample_subsets(
    probs: torch.Tensor, num: int, size: int, generator: torch.Generator | None
) -> torch.Tensor:
    """Draw `num` subsets of `size` distinct indices per row, with probability ~ probs.

    Uses the Gumbel-top-k trick (equivalent to sequential sampling without replacement).
    Entries with zero probability are drawn only when a row has fewer than `size` positive ones.

    probs: [B x K] -> indices [B x num x size]
    """
    batch, k = probs.shape
    size = min(size, k)
    logp = torch.log(probs.clamp_min(0.0).float() + 1e-30)  # [B x K]
    # Drawn on the generator's device, so a CPU generator gives the same subsets on any device.
    rng_device = generator.device if generator is not None else probs.device
    uniform = torch.rand(batch, num, k, generator=generator, device=rng_device).to(probs.device).clamp_(1e-12, 1.0)
    keys = logp.unsqueeze(1) - torch.log(-torch.log(uniform))
    return keys.topk(size, dim=-1).indices

def _fit_subsets(
    idx: torch.Tensor, source: torch.Tensor, target: torch.Tensor, weights: torch.Tensor
) -> torch.Tensor:
    """Weighted Procrustes on each sampled subset. idx: [B x H x S] -> [B x H x 4 x 4]"""
    batch, hyp, size = idx.shape
    flat = idx.reshape(batch, hyp * size)

    def gather(points: torch.Tensor) -> torch.Tensor:
        return torch.gather(points, 1, flat.unsqueeze(-1).expand(-1, -1, 3)).reshape(batch * hyp, size, 3)

    w = torch.gather(weights, 1, flat).reshape(batch * hyp, size)
    fits = weighted_procrustes(gather(source), gather(target), w.clamp_min(1e-6))
    return fits.reshape(batch, hyp, 4, 4)


def wp_ransac(
    source: torch.Tensor,
    target: torch.Tensor,
    weights: torch.Tensor,
    config: RansacConfig = RansacConfig(),
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Robust rigid registration of correspondence sets, batched over pairs.

    Hypotheses come from weighted random 5-subsets (probability ~ weight); each is scored by
    the sum of soft inlier scores over correspondences with positive weight; the best one
    re-weights the correspondences (w * exp(-r / scale)) and a final weighted Procrustes on
    all correspondences gives the result. Hypothesis selection is not differentiable; the
    final fit is differentiable in `weights`, `source` and `target`. Pairs are processed in
    batches of `config.pairs_per_batch` to bound memory.

    source: [B x K x 3], target: [B x K x 3], weights: [B x K] (0 = padding / excluded)
    -> (target_from_source [B x 4 x 4] float64, refined_weights [B x K])
    """
    if source.ndim != 3 or source.shape != target.shape or weights.shape != source.shape[:2]:
        raise ValueError(
            f"wp_ransac: expected source/target [B x K x 3] and weights [B x K], got "
            f"{tuple(source.shape)}, {tuple(target.shape)}, {tuple(weights.shape)}"
        )
    if source.shape[0] > config.pairs_per_batch:
        parts = [
            wp_ransac(source[s:s + config.pairs_per_batch], target[s:s + config.pairs_per_batch],
                      weights[s:s + config.pairs_per_batch], config, generator)
            for s in range(0, source.shape[0], config.pairs_per_batch)
        ]
        return torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])
    src_d, tgt_d = source.detach().double(), target.detach().double()
    w_d = weights.detach().double().clamp_min(0.0)
    present = (w_d > 0).double()

    with torch.no_grad():
        idx = _sample_subsets(w_d, config.num_hypotheses, config.subset_size, generator)
        hyps = _fit_subsets(idx, src_d, tgt_d, w_d)
        scores = soft_inlier_scores(hyps, src_d, tgt_d, config.inlier_scale)  # [B x H x K]
        totals = (scores * present.unsqueeze(1)).sum(-1)  # [B x H]

        if config.second_round_hypotheses > 0:
            seeds = min(config.second_round_seeds, hyps.shape[1])
            top = totals.topk(seeds, dim=1).indices  # [B x S]
            seed_scores = torch.gather(scores, 1, top.unsqueeze(-1).expand(-1, -1, scores.shape[-1]))
            per_seed = max(1, config.second_round_hypotheses // seeds)
            local_probs = (w_d.unsqueeze(1) * seed_scores).reshape(-1, scores.shape[-1])  # [(B*S) x K]
            local_idx = _sample_subsets(local_probs, per_seed, config.subset_size, generator)
            local_idx = local_idx.reshape(w_d.shape[0], seeds * per_seed, -1)
            local_hyps = _fit_subsets(local_idx, src_d, tgt_d, w_d)
            local_scores = soft_inlier_scores(local_hyps, src_d, tgt_d, config.inlier_scale)
            hyps = torch.cat([hyps, local_hyps], dim=1)
            scores = torch.cat([scores, local_scores], dim=1)
            totals = torch.cat([totals, (local_scores * present.unsqueeze(1)).sum(-1)], dim=1)

        best = totals.argmax(dim=1)  # [B]
        best_scores = scores[torch.arange(scores.shape[0], device=scores.device), best]  # [B x K]

    refined = weights * best_scores.to(weights.dtype)
    transform = weighted_procrustes(source, target, refined)
    return transform, refined


@dataclass(frozen=True)
class InlierConfig:
    """Hard inliers for the refits: residual < base_m + depth_slope * z^2 (depth noise grows ~z^2)."""

    base_m: float = 0.02  # inlier threshold at zero depth
    depth_slope: float = 0.01  # + slope * z^2 (z = larger depth of the two points), metres
    refits: int = 2  # weighted-Procrustes refits on the hard inliers (0 = none)
    min_inliers: int = 3  # a pair with fewer hard inliers keeps its previous transform
    # Refit weights: input weight / threshold^2 (the threshold is the noise model, so this is
    # inverse-variance weighting), or the input weights alone when False. With depth noise ~z^2
    # the plain refit is less accurate than wp_ransac's soft weights; this one is more accurate
    # than both (tests/syncmatch/test_ransac_inliers.py).
    inverse_variance: bool = True

    def __post_init__(self) -> None:
        if self.base_m <= 0 or self.depth_slope < 0 or self.refits < 0 or self.min_inliers < 3:
            raise ValueError(f"InlierConfig: need base_m > 0, depth_slope >= 0, refits >= 0 and "
                             f"min_inliers >= 3, got {self}")


@dataclass
class RansacResult:
    """WP-RANSAC followed by hard-inlier refits.

    transform: [B x 4 x 4] float64 target_from_source; weights: [B x K] soft weights
    w * exp(-residual / inlier_scale) against the final transform (as wp_ransac does against its
    best hypothesis); inliers: [B x K] bool (weight > 0 and residual < threshold);
    num_inliers: [B] long; residual: [B] float64 median residual of the inliers (metres, nan when none).
    """

    transform: torch.Tensor
    weights: torch.Tensor
    inliers: torch.Tensor
    num_inliers: torch.Tensor
    residual: torch.Tensor


def _residuals(transform: torch.Tensor, source: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """transform: [B x 4 x 4], source/target: [B x K x 3] -> ||T s - t|| [B x K]"""
    moved = source @ transform[:, :3, :3].transpose(-1, -2) + transform[:, None, :3, 3]
    return (moved - target).norm(dim=-1)


@torch.no_grad()
def wp_ransac_inliers(
    source: torch.Tensor,
    target: torch.Tensor,
    weights: torch.Tensor,
    config: RansacConfig = RansacConfig(),
    inliers: InlierConfig = InlierConfig(),
    generator: torch.Generator | None = None,
) -> RansacResult:
    """`wp_ransac`, then `inliers.refits` rounds of: hard inliers under the depth-dependent
    threshold -> weighted Procrustes on those inliers only (input weights, divided by the squared
    threshold when `inliers.inverse_variance`). Not differentiable.

    Points are in their own camera frames (z = depth). A pair with fewer than
    `inliers.min_inliers` hard inliers keeps its previous transform.

    source: [B x K x 3], target: [B x K x 3], weights: [B x K] (0 = padding / excluded)
    -> RansacResult (transform [B x 4 x 4] float64, weights/inliers [B x K], num_inliers/residual [B])
    """
    transform, _ = wp_ransac(source, target, weights, config, generator)
    src, tgt = source.double(), target.double()
    w = weights.double().clamp_min(0.0)
    depth = torch.maximum(src[..., 2], tgt[..., 2]).clamp_min(0.0)
    threshold = inliers.base_m + inliers.depth_slope * depth**2  # [B x K]

    def hard(t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        residual = _residuals(t, src, tgt)
        return (w > 0) & (residual < threshold), residual

    fit_weights = w / threshold**2 if inliers.inverse_variance else w
    mask, residual = hard(transform)
    for _ in range(inliers.refits):
        refit = weighted_procrustes(src, tgt, fit_weights * mask.double())
        enough = mask.sum(1) >= inliers.min_inliers
        transform = torch.where(enough[:, None, None], refit, transform)
        mask, residual = hard(transform)
    median = torch.where(mask, residual, torch.full_like(residual, float("nan"))).nanmedian(dim=1).values
    soft = (weights * torch.exp(-residual / config.inlier_scale).to(weights.dtype)).detach()
    return RansacResult(transform, soft, mask, mask.sum(1), median)
