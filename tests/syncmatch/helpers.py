"""Synthetic poses and pairwise measurements with known answers (float64)."""

from __future__ import annotations

import torch

from syncmatch.model import make_pairs
from syncmatch.geometry import anchor_to_first, make_transform, random_rotation, random_walk_poses, relative_transforms


def random_poses(num_views: int, generator: torch.Generator, spread: float = 1.0) -> torch.Tensor:
    """Arbitrary world_from_cam poses, view 0 = identity. -> [N x 4 x 4]"""
    rot = random_rotation((num_views,), 180.0, generator)
    trans = torch.randn(num_views, 3, generator=generator, dtype=torch.float64) * spread
    return anchor_to_first(make_transform(rot, trans))


def trajectory(num_views: int, generator: torch.Generator, step_deg: float = 3.0, step_m: float = 0.05) -> torch.Tensor:
    """A smooth-ish random walk of camera poses (a video). -> [N x 4 x 4]"""
    return random_walk_poses(num_views, generator, step_deg, step_m)


def window_pairs(num_views: int, window: int) -> torch.Tensor:
    """Pairs with 0 < j - i < window (window >= num_views gives all pairs). -> [P x 2]"""
    return make_pairs(num_views, "window", window)


def noisy_relative(
    poses: torch.Tensor, pairs: torch.Tensor, rot_deg: float, trans_m: float, generator: torch.Generator
) -> torch.Tensor:
    """cam_i_from_cam_j for each pair, right-multiplied by a random perturbation. -> [P x 4 x 4]"""
    rel = relative_transforms(poses, pairs)
    noise = make_transform(
        random_rotation((len(pairs),), rot_deg, generator),
        torch.randn(len(pairs), 3, generator=generator, dtype=torch.float64) * trans_m,
    )
    return rel @ noise
