import math

import pytest
import torch

from syncmatch.geometry import (
    axis_angle_to_matrix,
    invert_transform,
    make_transform,
    polar_rotation,
    project_to_so3,
    random_rotation,
    rotation_error_deg,
    transform_points,
)
from syncmatch.procrustes import weighted_procrustes


def test_axis_angle_and_inverse_roundtrip():
    g = torch.Generator().manual_seed(1)
    rot = axis_angle_to_matrix(torch.tensor([[0.0, 0.0, math.pi / 2]], dtype=torch.float64))
    assert torch.allclose(rot[0] @ torch.tensor([1.0, 0, 0], dtype=torch.float64),
                          torch.tensor([0.0, 1, 0], dtype=torch.float64), atol=1e-12)
    pose = make_transform(random_rotation((4,), 180.0, g), torch.randn(4, 3, generator=g, dtype=torch.float64))
    assert torch.allclose(invert_transform(pose) @ pose, torch.eye(4, dtype=torch.float64).expand(4, 4, 4), atol=1e-12)


def test_projections_give_rotations_and_fix_reflections():
    g = torch.Generator().manual_seed(2)
    rot = random_rotation((8,), 180.0, g)
    noisy = 2.5 * rot + 0.05 * torch.randn(8, 3, 3, generator=g, dtype=torch.float64)
    for project in (project_to_so3, polar_rotation):
        out = project(noisy)
        assert torch.allclose(out @ out.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(8, 3, 3), atol=1e-9)
        assert torch.allclose(torch.det(out), torch.ones(8, dtype=torch.float64), atol=1e-9)
        assert rotation_error_deg(out, rot).max() < 3.0
    assert torch.allclose(polar_rotation(noisy), project_to_so3(noisy), atol=1e-9)
    mirrored = rot @ torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64))
    assert torch.allclose(torch.det(polar_rotation(mirrored)), torch.ones(8, dtype=torch.float64), atol=1e-9)


def test_polar_rotation_gradient_is_finite_on_exact_rotations():
    rot = random_rotation((3,), 180.0, torch.Generator().manual_seed(3)).requires_grad_(True)
    polar_rotation(rot * 0.7).sum().backward()
    assert torch.isfinite(rot.grad).all()


def _clean_set(generator, count=200):
    src = torch.randn(1, count, 3, generator=generator, dtype=torch.float64)
    pose = make_transform(random_rotation((1,), 180.0, generator), torch.randn(1, 3, generator=generator, dtype=torch.float64))
    return src, transform_points(pose, src), pose


def test_procrustes_exact_on_clean_correspondences():
    g = torch.Generator().manual_seed(4)
    src, tgt, pose = _clean_set(g)
    weights = torch.rand(1, src.shape[1], generator=g, dtype=torch.float64)
    est = weighted_procrustes(src, tgt, weights)
    assert est.dtype == torch.float64
    assert torch.allclose(est, pose, atol=1e-10)


def test_procrustes_noisy_and_weights_select_inliers():
    g = torch.Generator().manual_seed(5)
    src, tgt, pose = _clean_set(g)
    tgt = tgt + 0.002 * torch.randn(tgt.shape, generator=g, dtype=torch.float64)
    tgt[:, :50] += 1.0  # gross outliers, weight zero
    weights = torch.ones(1, src.shape[1], dtype=torch.float64)
    weights[:, :50] = 0.0
    est = weighted_procrustes(src, tgt, weights)
    assert rotation_error_deg(est[:, :3, :3], pose[:, :3, :3]).item() < 0.1
    assert (est[:, :3, 3] - pose[:, :3, 3]).norm().item() < 0.002


def test_procrustes_is_reflection_safe():
    # A planar point set mirrored through its plane: best orthogonal map is a reflection.
    g = torch.Generator().manual_seed(6)
    src = torch.randn(1, 30, 3, generator=g, dtype=torch.float64)
    src[..., 2] = 0.0
    tgt = src.clone()
    tgt[..., 1] *= -1.0
    est = weighted_procrustes(src, tgt, torch.ones(1, 30, dtype=torch.float64))
    assert torch.det(est[0, :3, :3]).item() == pytest.approx(1.0, abs=1e-9)


def test_procrustes_differentiable_in_weights():
    g = torch.Generator().manual_seed(7)
    src, tgt, _ = _clean_set(g, count=12)
    tgt = tgt + 0.05 * torch.randn(tgt.shape, generator=g, dtype=torch.float64)
    weights = torch.rand(1, 12, generator=g, dtype=torch.float64).add(0.1).requires_grad_(True)
    torch.autograd.gradcheck(lambda w: weighted_procrustes(src, tgt, w), (weights,))


def test_procrustes_rejects_bad_shapes():
    with pytest.raises(ValueError, match="weights"):
        weighted_procrustes(torch.zeros(1, 5, 3), torch.zeros(1, 5, 3), torch.zeros(1, 4))
