"""SE(3)/SO(3) helpers shared by the whole library.

Convention: 4x4 homogeneous matrices acting on column vectors, named `a_from_b`
(`x_a = a_from_b @ x_b`), OpenCV camera axes (x right, y down, z forward).
All functions broadcast over leading batch dimensions and keep the device and dtype of
their inputs.
"""

from __future__ import annotations

import math

import torch


def make_transform(rotation: torch.Tensor, translation: torch.Tensor) -> torch.Tensor:
    """Assemble homogeneous transforms.

    rotation: [... x 3 x 3], translation: [... x 3] -> [... x 4 x 4]
    """
    batch = rotation.shape[:-2]
    out = torch.zeros(*batch, 4, 4, dtype=rotation.dtype, device=rotation.device)
    out[..., :3, :3] = rotation
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1.0
    return out


def invert_transform(transform: torch.Tensor) -> torch.Tensor:
    """Invert rigid transforms using R^T (no general matrix inverse).

    transform: [... x 4 x 4] (a_from_b) -> [... x 4 x 4] (b_from_a)
    """
    rot_t = transform[..., :3, :3].transpose(-1, -2)
    trans = -(rot_t @ transform[..., :3, 3:4])[..., 0]
    return make_transform(rot_t, trans)


def transform_points(transform: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply rigid transforms to point sets.

    transform: [... x 4 x 4], points: [... x M x 3] -> [... x M x 3]
    """
    rot = transform[..., :3, :3]
    trans = transform[..., :3, 3]
    return points @ rot.transpose(-1, -2) + trans.unsqueeze(-2)


def project_to_so3(matrix: torch.Tensor) -> torch.Tensor:
    """Nearest rotation (Frobenius) to each 3x3 matrix, reflection-safe via SVD.

    matrix: [... x 3 x 3] -> [... x 3 x 3] with det = +1
    """
    u, _, vh = torch.linalg.svd(matrix)
    det = torch.det(u @ vh)
    fix = torch.ones(*matrix.shape[:-2], 3, dtype=matrix.dtype, device=matrix.device)
    fix[..., 2] = torch.sign(det) + (det == 0).to(matrix.dtype)
    return u @ torch.diag_embed(fix) @ vh


def axis_angle_to_matrix(axis_angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula (so(3) exponential).

    axis_angle: [... x 3] (radians times unit axis) -> [... x 3 x 3]
    """
    theta = axis_angle.norm(dim=-1, keepdim=True).unsqueeze(-1)  # [... x 1 x 1]
    zeros = torch.zeros_like(axis_angle[..., 0])
    x, y, z = axis_angle.unbind(-1)
    skew = torch.stack([zeros, -z, y, z, zeros, -x, -y, x, zeros], dim=-1)
    skew = skew.reshape(*axis_angle.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device).expand_as(skew)
    small = theta < 1e-8
    safe = torch.where(small, torch.ones_like(theta), theta)
    sin_term = torch.where(small, 1.0 - theta**2 / 6.0, torch.sin(safe) / safe)
    cos_term = torch.where(small, 0.5 - theta**2 / 24.0, (1.0 - torch.cos(safe)) / safe**2)
    return eye + sin_term * skew + cos_term * (skew @ skew)


def random_rotation(
    shape: tuple[int, ...] = (),
    max_angle_deg: float = 180.0,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Rotations about uniformly random axes with angles uniform in [0, max_angle_deg].

    -> [*shape x 3 x 3]
    """
    axis = torch.randn(*shape, 3, generator=generator, dtype=dtype, device=device)
    axis = axis / axis.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    angle = torch.rand(*shape, 1, generator=generator, dtype=dtype, device=device)
    return axis_angle_to_matrix(axis * angle * math.radians(max_angle_deg))


def random_walk_poses(
    num_views: int, generator: torch.Generator | None = None, step_deg: float = 3.0, step_m: float = 0.05
) -> torch.Tensor:
    """A video-like camera path: each step turns by up to ``step_deg`` and moves by a Gaussian of
    ``step_m`` per axis, starting at the identity. -> world_from_cam [N x 4 x 4] float64"""
    steps = make_transform(
        random_rotation((num_views - 1,), step_deg, generator),
        torch.randn(num_views - 1, 3, generator=generator, dtype=torch.float64) * step_m,
    )
    poses = [torch.eye(4, dtype=torch.float64)]
    for k in range(num_views - 1):
        poses.append(poses[-1] @ steps[k])
    return torch.stack(poses)


def rotation_error_deg(rot_a: torch.Tensor, rot_b: torch.Tensor) -> torch.Tensor:
    """Geodesic angle between rotations, in degrees.

    rot_a, rot_b: [... x 3 x 3] -> [...]
    """
    rel = rot_a.transpose(-1, -2) @ rot_b
    cos = ((rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0).clamp(-1.0, 1.0)
    return torch.rad2deg(torch.acos(cos))


def relative_transforms(world_from_cam: torch.Tensor, pairs: torch.Tensor) -> torch.Tensor:
    """`cam_i_from_cam_j` for each pair (i, j) from absolute poses.

    world_from_cam: [N x 4 x 4], pairs: [P x 2] (long) -> [P x 4 x 4]
    """
    return invert_transform(world_from_cam[pairs[:, 0]]) @ world_from_cam[pairs[:, 1]]


def anchor_to_first(world_from_cam: torch.Tensor) -> torch.Tensor:
    """Re-express poses so that view 0 is the world frame (pose 0 becomes identity).

    world_from_cam: [N x 4 x 4] -> [N x 4 x 4]
    """
    return invert_transform(world_from_cam[:1]) @ world_from_cam


def pose_errors(estimate: torch.Tensor, reference: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-view rotation (deg) and translation (same unit as input) errors, both anchored at view 0.

    estimate, reference: [N x 4 x 4] world_from_cam -> (rot_err [N], trans_err [N])
    """
    est = anchor_to_first(estimate)
    ref = anchor_to_first(reference.to(est.dtype))
    rot = rotation_error_deg(est[:, :3, :3], ref[:, :3, :3])
    trans = (est[:, :3, 3] - ref[:, :3, 3]).norm(dim=-1)
    return rot, trans


def polar_rotation(matrix: torch.Tensor, iterations: int = 12) -> torch.Tensor:
    """Nearest rotation with gradients that stay finite for (scaled) near-rotations.

    The SVD's backward pass divides by differences of singular values, which are all equal for a
    scaled rotation; the scaled Newton iteration X <- (g X + (g X)^-T) / 2 for the polar factor
    has a well-conditioned derivative there. Matrices with det <= 0 (no proper polar rotation)
    fall back to the SVD projection.

    matrix: [... x 3 x 3] -> [... x 3 x 3] with det = +1
    """
    det = torch.det(matrix)
    positive = det > 0
    x = matrix / det.abs().clamp_min(1e-300).pow(1.0 / 3.0)[..., None, None]
    x = torch.where(positive[..., None, None], x, torch.eye(3, dtype=x.dtype, device=x.device).expand_as(x))
    for _ in range(iterations):
        inv_t = torch.linalg.inv(x).transpose(-1, -2)
        gamma = (inv_t.flatten(-2).norm(dim=-1) / x.flatten(-2).norm(dim=-1)).sqrt()[..., None, None]
        step = 0.5 * (gamma * x + inv_t / gamma)
        done = bool(((step - x).detach().abs().amax() < 1e-14))
        x = step
        if done:  # quadratic convergence: one more step would change nothing
            break
    if bool(positive.all()):
        return x
    return torch.where(positive[..., None, None], x, project_to_so3(matrix))
