import torch
import torch.nn.functional as F

from syncmatch.correspondence import MatchConfig, match_pairs
from syncmatch.geometry import make_transform, random_rotation, relative_transforms, transform_points
from syncmatch.losses import pairwise_loss, registration_loss, synchronized_loss
from syncmatch.refinement import gart_correspondences


def _two_views(generator, count=800, dim=32, feature_noise=0.9):
    """View 1 sees the same points as view 0 (shuffled), with noisy copies of their features."""
    cam0 = torch.rand(count, 3, generator=generator) * torch.tensor([2.0, 2.0, 2.0]) + torch.tensor([-1.0, -1.0, 2.0])
    world_from_cam = torch.stack([
        torch.eye(4, dtype=torch.float64),
        make_transform(random_rotation((), 10.0, generator), torch.tensor([0.3, 0.0, 0.1], dtype=torch.float64)),
    ])
    perm = torch.randperm(count, generator=generator)
    cam1 = transform_points(torch.linalg.inv(world_from_cam[1]).float(), cam0)[perm]
    f0 = F.normalize(torch.randn(count, dim, generator=generator), dim=-1)
    f1 = F.normalize(f0[perm] + feature_noise * torch.randn(count, dim, generator=generator) / dim**0.5, dim=-1)
    feats = torch.stack([f0, f1])
    points = torch.stack([cam0, cam1])
    valid = torch.ones(2, count, dtype=torch.bool)
    return feats, points, valid, world_from_cam


def _inlier_ratio(corr, points, world_from_cam, threshold=0.05):
    xi, xj = corr.gather_points(points)
    residual = (xi - transform_points(relative_transforms(world_from_cam, corr.pairs).float(), xj)).norm(dim=-1)
    return (residual < threshold).float().mean().item()


def test_gart_raises_the_inlier_ratio_of_noisy_matches():
    g = torch.Generator().manual_seed(50)
    feats, points, valid, truth = _two_views(g, feature_noise=2.0)
    pairs = torch.tensor([[0, 1]])
    config = MatchConfig(top_k=300)
    plain = match_pairs(feats, valid, pairs, config=config)
    # Synchronized poses are only approximately right: 1 degree / 2 cm off.
    approx = truth.clone()
    approx[1] = approx[1] @ make_transform(random_rotation((), 1.0, g), torch.tensor([0.02, -0.01, 0.0], dtype=torch.float64))
    refined = gart_correspondences(feats, points, valid, approx, pairs, spatial_weight=10.0, config=config)
    before = _inlier_ratio(plain, points, truth)
    after = _inlier_ratio(refined, points, truth)
    print(f'inlier ratio: feature-only {before:.2f}, GART {after:.2f}')
    assert before < 0.6
    assert after > 0.95 and after > before + 0.2
    # lambda = 0 is plain feature matching again.
    same = gart_correspondences(feats, points, valid, approx, pairs, spatial_weight=0.0, config=config)
    assert torch.equal(same.idx_j, plain.idx_j)


def test_registration_losses():
    g = torch.Generator().manual_seed(51)
    feats, points, valid, truth = _two_views(g, count=200, feature_noise=0.0)
    corr = match_pairs(feats, valid, torch.tensor([[0, 1]]), config=MatchConfig(top_k=100))
    exact = relative_transforms(truth, corr.pairs)
    assert pairwise_loss(corr, points, exact).item() < 1e-5
    assert synchronized_loss(corr, points, truth).item() < 1e-5
    shifted = exact.clone()
    shifted[:, 0, 3] += 0.1
    assert abs(pairwise_loss(corr, points, shifted).item() - 0.1) < 1e-4  # weighted mean residual
    moved = truth.clone()
    moved[1, 0, 3] -= 0.1
    assert torch.allclose(synchronized_loss(corr, points, moved), pairwise_loss(corr, points, relative_transforms(moved, corr.pairs)))
    # L1-normalised weights: scaling all weights leaves the loss unchanged; gradients reach weights.
    xi, xj = corr.gather_points(points)
    w = corr.weights.clone().requires_grad_(True)
    loss = registration_loss(xi, xj, w, shifted)
    assert torch.allclose(loss, registration_loss(xi, xj, 3.0 * w, shifted))
    loss.sum().backward()
    assert torch.isfinite(w.grad).all()
