"""Synthetic synchronization problems for the benchmark: known poses, perturbed pairwise transforms."""

from __future__ import annotations

import math

import torch

from syncmatch.geometry import axis_angle_to_matrix, make_transform, random_rotation, random_walk_poses, relative_transforms


def scene_poses(num_views: int, generator: torch.Generator) -> torch.Tensor:
    """Cameras in a 2 m cube with orientations within 45 degrees of view 0. -> [N x 4 x 4] world_from_cam"""
    rot = random_rotation((num_views,), 45.0, generator)
    trans = torch.rand(num_views, 3, generator=generator, dtype=torch.float64) * 2.0 - 1.0
    poses = make_transform(rot, trans)
    return torch.linalg.solve(poses[:1], poses)


def video_poses(num_views: int, generator: torch.Generator, step_deg: float = 2.0, step_m: float = 0.03) -> torch.Tensor:
    """A random-walk camera path (for the long-sequence study). -> [N x 4 x 4]"""
    return random_walk_poses(num_views, generator, step_deg, step_m)


def perturbation(count: int, rot_deg: float, trans_m: float, generator: torch.Generator) -> torch.Tensor:
    """Rigid perturbations with a random axis and angle exactly `rot_deg`, and a random direction
    with length exactly `trans_m`. -> [count x 4 x 4]"""
    axis = torch.randn(count, 3, generator=generator, dtype=torch.float64)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    direction = torch.randn(count, 3, generator=generator, dtype=torch.float64)
    direction = direction / direction.norm(dim=-1, keepdim=True)
    return make_transform(axis_angle_to_matrix(axis * math.radians(rot_deg)), direction * trans_m)


def noisy_pairwise(poses: torch.Tensor, pairs: torch.Tensor, rot_deg: float, trans_m: float,
                   generator: torch.Generator) -> torch.Tensor:
    """cam_i_from_cam_j per pair with an independent perturbation each. -> [P x 4 x 4]"""
    return relative_transforms(poses, pairs) @ perturbation(len(pairs), rot_deg, trans_m, generator)
