import pytest
import torch

from syncmatch.geometry import make_transform, random_rotation, rotation_error_deg, transform_points
from syncmatch.ransac import RansacConfig, wp_ransac


def _problem(generator, batch=3, count=400, outlier_ratio=0.5, noise=0.0):
    src = torch.rand(batch, count, 3, generator=generator, dtype=torch.float64) * torch.tensor([4.0, 3.0, 2.0]) + torch.tensor([-2.0, -1.5, 1.0])
    pose = make_transform(random_rotation((batch,), 60.0, generator),
                          torch.randn(batch, 3, generator=generator, dtype=torch.float64) * 0.5)
    tgt = transform_points(pose, src) + noise * torch.randn(batch, count, 3, generator=generator, dtype=torch.float64)
    outliers = torch.rand(batch, count, generator=generator) < outlier_ratio
    junk = torch.rand(batch, count, 3, generator=generator, dtype=torch.float64) * 4.0 - 2.0
    tgt = torch.where(outliers.unsqueeze(-1), junk, tgt)
    # Ratio-test-like weights carrying no information about which matches are right.
    weights = torch.rand(batch, count, generator=generator, dtype=torch.float64)
    return src, tgt, weights, pose, outliers


@pytest.mark.parametrize("noise", [0.0, 0.005])
def test_wp_ransac_recovers_pose_with_half_outliers(noise):
    g = torch.Generator().manual_seed(11)
    src, tgt, weights, pose, outliers = _problem(g, noise=noise)
    est, refined = wp_ransac(src, tgt, weights, RansacConfig(), generator=g)
    rot_err = rotation_error_deg(est[:, :3, :3], pose[:, :3, :3])
    trans_err = (est[:, :3, 3] - pose[:, :3, 3]).norm(dim=-1)
    assert outliers.float().mean() > 0.45
    assert rot_err.max() < 0.5
    assert trans_err.max() < 0.01
    # Re-weighting pushes (most) outlier weight towards zero.
    assert refined[outliers].mean() < 0.1 * refined[~outliers].mean()


def test_plain_weighted_procrustes_fails_on_the_same_problem():
    from syncmatch.procrustes import weighted_procrustes

    g = torch.Generator().manual_seed(11)
    src, tgt, weights, pose, _ = _problem(g)
    est = weighted_procrustes(src, tgt, weights)
    assert (est[:, :3, 3] - pose[:, :3, 3]).norm(dim=-1).min() > 0.05


def test_wp_ransac_deterministic_and_differentiable():
    g = torch.Generator().manual_seed(12)
    src, tgt, weights, _, _ = _problem(g, batch=2, count=100)
    conf = RansacConfig(num_hypotheses=64, second_round_hypotheses=64)
    a, _ = wp_ransac(src, tgt, weights, conf, torch.Generator().manual_seed(0))
    b, _ = wp_ransac(src, tgt, weights, conf, torch.Generator().manual_seed(0))
    assert torch.equal(a, b)
    w = weights.clone().requires_grad_(True)
    est, _ = wp_ransac(src, tgt, w, conf, torch.Generator().manual_seed(0))
    est[:, :3, 3].sum().backward()
    assert torch.isfinite(w.grad).all() and w.grad.abs().sum() > 0


def test_wp_ransac_ignores_zero_weight_padding():
    g = torch.Generator().manual_seed(13)
    src, tgt, weights, pose, _ = _problem(g, batch=1, count=200, outlier_ratio=0.0)
    weights[:, 100:] = 0.0
    tgt[:, 100:] = 100.0  # padding garbage
    est, _ = wp_ransac(src, tgt, weights, RansacConfig(num_hypotheses=32, second_round_hypotheses=0), g)
    assert torch.allclose(est, pose, atol=1e-8)
