"""GART: geometry-aware ratio test on world coordinates from the synchronized poses."""

from __future__ import annotations

import torch

from .correspondence import Correspondences, MatchConfig, match_pairs
from .geometry import transform_points


def gart_correspondences(
    feats: torch.Tensor,
    points: torch.Tensor,
    valid: torch.Tensor,
    world_from_cam: torch.Tensor,
    pairs: torch.Tensor,
    spatial_weight: float = 10.0,
    config: MatchConfig = MatchConfig(),
) -> Correspondences:
    """Re-match with D = D_cos(f_p, f_q) + spatial_weight * ||x_p - x_q|| on world coordinates.

    Same ratio test (w = 1 - d1/d2) and top-k as the feature matching; kNN indices are not
    differentiable, the weights are (in features and poses).

    feats: [N x M x D] (L2-normalised), points: [N x M x 3] camera frame, valid: [N x M] bool,
    world_from_cam: [N x 4 x 4], pairs: [P x 2] -> Correspondences (K = config.top_k)
    """
    world = transform_points(world_from_cam.to(points.dtype), points)
    return match_pairs(feats, valid, pairs, xyz=world, spatial_weight=spatial_weight, config=config)
