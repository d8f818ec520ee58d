"""Every public tensor function runs where its inputs live; CUDA results match CPU ones."""

import pytest
import torch

from syncmatch import (
    BackboneConfig,
    MatchConfig,
    MultiviewConfig,
    MultiviewModel,
    RansacConfig,
    feature_pointcloud,
    match_pairs,
    synchronize,
    synchronize_eig,
    synchronize_sparse,
    wp_ransac,
)

from .helpers import noisy_relative, random_poses, window_pairs

DEVICES = [
    "cpu",
    pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")),
]


@pytest.mark.parametrize("device", DEVICES)
def test_synchronizers_follow_input_device(device):
    g = torch.Generator().manual_seed(60)
    poses = random_poses(8, g)
    pairs = window_pairs(8, 4)
    rel = noisy_relative(poses, pairs, 2.0, 0.02, g)
    conf = torch.rand(len(pairs), generator=g, dtype=torch.float64) + 0.5
    for fn in (lambda *a: synchronize(8, *a).world_from_cam, lambda *a: synchronize_eig(8, *a),
               lambda *a: synchronize_sparse(8, *a)):
        ref = fn(pairs, rel, conf)
        out = fn(pairs.to(device), rel.to(device), conf.to(device))
        assert out.device.type == device
        assert torch.allclose(out.cpu(), ref, atol=1e-8)


@pytest.mark.parametrize("device", DEVICES)
def test_matching_ransac_and_model_follow_input_device(device):
    g = torch.Generator().manual_seed(61)
    feats = torch.nn.functional.normalize(torch.randn(3, 16, 6, 8, generator=g), dim=1)
    depth = torch.rand(3, 24, 32, generator=g) + 1.0
    k = torch.tensor([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]]).repeat(3, 1, 1)
    points, flat, valid = feature_pointcloud(feats.to(device), depth.to(device), k.to(device))
    assert points.device.type == device
    corr = match_pairs(flat, valid, torch.tensor([[0, 1], [1, 2]], device=device), config=MatchConfig(top_k=20))
    assert corr.weights.device.type == device
    xi, xj = corr.gather_points(points)
    conf = RansacConfig(num_hypotheses=16, second_round_hypotheses=16)
    out, _ = wp_ransac(xj, xi, corr.weights, conf, torch.Generator().manual_seed(0))
    ref, _ = wp_ransac(xj.cpu(), xi.cpu(), corr.weights.cpu(), conf, torch.Generator().manual_seed(0))
    assert out.device.type == device and torch.allclose(out.cpu(), ref, atol=1e-5)
    model = MultiviewModel(MultiviewConfig(backbone=BackboneConfig(8, (8, 8, 8, 16), (1, 1, 1, 1), 16),
                                           ransac=conf, matching=MatchConfig(top_k=30))).to(device).eval()
    with torch.no_grad():
        result = model(torch.rand(3, 3, 24, 32, generator=g).to(device), depth.to(device), k.to(device),
                       torch.Generator().manual_seed(0))
    assert result.world_from_cam.device.type == device and torch.isfinite(result.world_from_cam).all()
