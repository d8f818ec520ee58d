"""Self-supervised registration losses (El Banani & Johnson's BYOC loss, paper Sec. 3.6)."""

from __future__ import annotations

import torch

from .correspondence import Correspondences
from .geometry import relative_transforms, transform_points


def registration_loss(
    points_i: torch.Tensor, points_j: torch.Tensor, weights: torch.Tensor, i_from_j: torch.Tensor
) -> torch.Tensor:
    """Per-pair sum_k w_k ||x_ik - T x_jk||_2 with w L1-normalised per pair.

    points_i, points_j: [P x K x 3], weights: [P x K] (>= 0), i_from_j: [P x 4 x 4] -> [P]
    """
    w = weights / weights.sum(-1, keepdim=True).clamp_min(1e-8)
    moved = transform_points(i_from_j.to(points_j.dtype), points_j)
    return (w * (points_i - moved).norm(dim=-1)).sum(-1)


def pairwise_loss(corr: Correspondences, points: torch.Tensor, i_from_j: torch.Tensor) -> torch.Tensor:
    """Loss of the pairwise WP-RANSAC transforms.

    points: [N x M x 3] camera frame, i_from_j: [P x 4 x 4] cam_i_from_cam_j -> [P]
    """
    xi, xj = corr.gather_points(points)
    return registration_loss(xi, xj, corr.weights, i_from_j)


def synchronized_loss(corr: Correspondences, points: torch.Tensor, world_from_cam: torch.Tensor) -> torch.Tensor:
    """Loss of the synchronized poses: sum_k w_k ||P_i x_ik - P_j x_jk|| (= pairwise with P_i^-1 P_j).

    points: [N x M x 3], world_from_cam: [N x 4 x 4] -> [P]
    """
    return pairwise_loss(corr, points, relative_transforms(world_from_cam, corr.pairs))
