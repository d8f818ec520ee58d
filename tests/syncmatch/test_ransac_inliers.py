import math

import torch

from syncmatch.geometry import make_transform, random_rotation, rotation_error_deg, transform_points
from syncmatch.ransac import InlierConfig, RansacConfig, wp_ransac, wp_ransac_inliers


def _frustum(generator, batch, count):
    """Points seen by a camera (OpenCV axes), depths 0.5-5 m. -> [B x K x 3]"""
    z = 0.5 + 4.5 * torch.rand(batch, count, generator=generator, dtype=torch.float64)
    uv = (torch.rand(batch, count, 2, generator=generator, dtype=torch.float64) - 0.5) * 1.2
    return torch.cat([uv * z[..., None], z[..., None]], dim=-1)


def _problem(generator, batch=3, count=400, outlier_ratio=0.6, cfg=InlierConfig()):
    src = _frustum(generator, batch, count)
    pose = make_transform(random_rotation((batch,), 20.0, generator),
                          torch.randn(batch, 3, generator=generator, dtype=torch.float64) * 0.15)
    clean = transform_points(pose, src)
    # Depth-dependent noise: a fifth of the threshold per axis, so true matches stay inside it.
    depth = torch.maximum(src[..., 2], clean[..., 2])
    sigma = 0.2 * (cfg.base_m + cfg.depth_slope * depth**2)
    tgt = clean + sigma[..., None] * torch.randn(batch, count, 3, generator=generator, dtype=torch.float64)
    outliers = torch.rand(batch, count, generator=generator) < outlier_ratio
    tgt = torch.where(outliers[..., None], _frustum(generator, batch, count), tgt)
    weights = torch.rand(batch, count, generator=generator, dtype=torch.float64)  # uninformative
    return src, tgt, weights, pose, outliers


def _errors(est, pose):
    return rotation_error_deg(est[:, :3, :3], pose[:, :3, :3]), (est[:, :3, 3] - pose[:, :3, 3]).norm(dim=-1)


def test_refits_recover_the_pose_and_the_inlier_set_with_60_percent_outliers():
    g = torch.Generator().manual_seed(21)
    src, tgt, weights, pose, outliers = _problem(g)
    assert outliers.float().mean() > 0.55
    result = wp_ransac_inliers(src, tgt, weights, RansacConfig(), InlierConfig(), torch.Generator().manual_seed(0))
    rot_err, trans_err = _errors(result.transform, pose)
    assert rot_err.max() < 0.3 and trans_err.max() < 0.01
    truth = ~outliers
    found = result.inliers
    precision = (found & truth).sum(1).double() / found.sum(1).double()
    recall = (found & truth).sum(1).double() / truth.sum(1).double()
    assert precision.min() > 0.95 and recall.min() > 0.95
    assert torch.equal(result.num_inliers, found.sum(1))
    # Inlier residuals are a fraction of the (depth-dependent) threshold, a few centimetres.
    assert (result.residual > 0).all() and (result.residual < 0.05).all()
    assert result.transform.dtype == torch.float64 and result.weights.shape == weights.shape
    # Inverse-variance refits on the hard inliers beat the soft-weighted WP-RANSAC fit (by ~30 %
    # on average over seeds); refits with the input weights alone still recover pose and inliers.
    plain, _ = wp_ransac(src, tgt, weights, RansacConfig(), torch.Generator().manual_seed(0))
    plain_rot, plain_trans = _errors(plain, pose)
    assert trans_err.mean() < plain_trans.mean() and rot_err.mean() < plain_rot.mean()
    flat = wp_ransac_inliers(src, tgt, weights, RansacConfig(), InlierConfig(inverse_variance=False),
                             torch.Generator().manual_seed(0))
    flat_rot, flat_trans = _errors(flat.transform, pose)
    assert flat_rot.max() < 0.5 and flat_trans.max() < 0.015
    assert ((flat.inliers & truth).sum() / truth.sum()) > 0.95


def test_zero_refits_keep_the_wp_ransac_transform():
    g = torch.Generator().manual_seed(22)
    src, tgt, weights, _, _ = _problem(g, batch=2, count=200)
    conf = RansacConfig(num_hypotheses=64, second_round_hypotheses=64)
    plain, _ = wp_ransac(src, tgt, weights, conf, torch.Generator().manual_seed(1))
    result = wp_ransac_inliers(src, tgt, weights, conf, InlierConfig(refits=0), torch.Generator().manual_seed(1))
    assert torch.equal(result.transform, plain)


def test_pairs_without_inliers_report_nan_and_keep_their_transform():
    g = torch.Generator().manual_seed(23)
    src, tgt, weights, pose, _ = _problem(g, batch=2, count=100, outlier_ratio=0.0)
    weights[1] = 0.0  # pair 1: nothing to fit
    weights[0, 3:] = 0.0  # pair 0: only three correspondences count
    result = wp_ransac_inliers(src, tgt, weights, RansacConfig(num_hypotheses=32, second_round_hypotheses=0),
                               generator=torch.Generator().manual_seed(2))
    assert result.num_inliers.tolist() == [3, 0]
    assert not result.inliers[0, 3:].any() and not result.inliers[1].any()
    assert math.isnan(float(result.residual[1])) and float(result.residual[0]) < 0.05
    assert torch.isfinite(result.transform).all()
    assert rotation_error_deg(result.transform[:1, :3, :3], pose[:1, :3, :3]).item() < 2.0
