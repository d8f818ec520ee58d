"""The multiview SyncMatch model: RGB-D views -> correspondences -> synchronized poses -> loss."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from enum import Enum

import torch
import torch.nn as nn

from .backbone import BackboneConfig, ResNetBackbone
from .confidence import mean_confidence, threshold_confidence
from .correspondence import Correspondences, MatchConfig, match_pairs
from .losses import pairwise_loss, synchronized_loss
from .pointcloud import PointCloudConfig, feature_pointcloud
from .ransac import RansacConfig, wp_ransac
from .refinement import gart_correspondences
from .sparse_sync import synchronize_sparse
from .synchronization import SyncConfig, synchronize

logger = logging.getLogger("syncpose.syncmatch")


class PairMode(str, Enum):
    """Which view pairs are registered."""

    ALL = "all"
    ADJACENT = "adjacent"
    WINDOW = "window"  # pairs with |i - j| < window


class SyncMethod(str, Enum):
    DENSE = "dense"  # repeated squaring (paper; differentiable)
    SPARSE = "sparse"  # block-banded linear solve (long sequences; no gradient)


def make_pairs(num_views: int, mode: PairMode | str = PairMode.ALL, window: int = 2) -> torch.Tensor:
    """View pairs (i, j), i < j. -> [P x 2] long"""
    mode = PairMode(mode)
    if num_views < 2:
        raise ValueError(f"need at least 2 views to form pairs, got {num_views}")
    if mode is PairMode.WINDOW and window < 2:
        raise ValueError(f"window must be >= 2 (pairs with |i - j| < window), got {window}")
    span = {PairMode.ALL: num_views, PairMode.ADJACENT: 2, PairMode.WINDOW: min(window, num_views)}[mode]
    first = torch.arange(num_views).repeat_interleave(span - 1)
    second = first + torch.arange(1, span).repeat(num_views)
    keep = second < num_views
    return torch.stack([first[keep], second[keep]], dim=1)


@dataclass(frozen=True)
class MultiviewConfig:
    """Every setting of the multiview model, with the paper's test-time defaults.

    gart_schedule: one refinement step per entry, the value being lambda in
    D = D_cos + lambda * ||x_p - x_q|| (metres). The paper uses lambda = 10; the reference code's
    schedule is 0 whenever N > 2, which is *not* reproduced here (set (0.0,) to get it).
    An empty schedule disables refinement.
    """

    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    pointcloud: PointCloudConfig = field(default_factory=PointCloudConfig)
    matching: MatchConfig = field(default_factory=MatchConfig)
    ransac: RansacConfig = field(default_factory=RansacConfig)
    sync: SyncConfig = field(default_factory=SyncConfig)
    pair_mode: PairMode = PairMode.ALL
    window: int = 2
    confidence_threshold: float = 0.4
    gart_schedule: tuple[float, ...] = (10.0,)
    sync_method: SyncMethod = SyncMethod.DENSE


@dataclass
class StepOutput:
    """One registration step (initial, then one per GART step), P pairs, N views.

    correspondences: K per pair; cam_i_from_cam_j: [P x 4 x 4] float64 WP-RANSAC transforms;
    confidence: [P] after thresholding; world_from_cam: [N x 4 x 4] float64 (view 0 = identity);
    loss_pairwise, loss_sync: [P] registration losses.
    """

    correspondences: Correspondences
    cam_i_from_cam_j: torch.Tensor
    confidence: torch.Tensor
    world_from_cam: torch.Tensor
    loss_pairwise: torch.Tensor
    loss_sync: torch.Tensor


@dataclass
class MultiviewOutput:
    """world_from_cam: [N x 4 x 4] final poses; steps: initial + refined; loss: scalar (sum of step means)."""

    world_from_cam: torch.Tensor
    steps: list[StepOutput]
    loss: torch.Tensor
    points: torch.Tensor  # [N x M x 3] camera-frame feature points
    valid: torch.Tensor  # [N x M] bool


class MultiviewModel(nn.Module):
    """N RGB-D views of one clip -> poses, correspondences, confidences and the training loss."""

    def __init__(self, config: MultiviewConfig = MultiviewConfig(), backbone: ResNetBackbone | None = None) -> None:
        super().__init__()
        self.config = config
        self.backbone = backbone if backbone is not None else ResNetBackbone(config.backbone)

    def register(
        self,
        corr: Correspondences,
        points: torch.Tensor,
        num_views: int,
        generator: torch.Generator | None = None,
    ) -> StepOutput:
        """WP-RANSAC per pair, confidence, synchronization and both losses for one correspondence set.

        points: [N x M x 3] camera frame -> StepOutput
        """
        cfg = self.config
        xi, xj = corr.gather_points(points)
        i_from_j, _ = wp_ransac(xj, xi, corr.weights, cfg.ransac, generator)
        conf = threshold_confidence(mean_confidence(corr.weights), corr.pairs, cfg.confidence_threshold)
        if SyncMethod(cfg.sync_method) is SyncMethod.SPARSE:
            world_from_cam = synchronize_sparse(num_views, corr.pairs, i_from_j, conf)
        else:
            world_from_cam = synchronize(num_views, corr.pairs, i_from_j, conf, cfg.sync).world_from_cam
        return StepOutput(
            correspondences=corr,
            cam_i_from_cam_j=i_from_j,
            confidence=conf,
            world_from_cam=world_from_cam,
            loss_pairwise=pairwise_loss(corr, points, i_from_j),
            loss_sync=synchronized_loss(corr, points, world_from_cam),
        )

    def forward(
        self,
        images: torch.Tensor,
        depth: torch.Tensor,
        intrinsics: torch.Tensor,
        generator: torch.Generator | None = None,
    ) -> MultiviewOutput:
        """images: [N x 3 x H x W] in [0, 1], depth: [N x H x W] metres (0 = invalid),
        intrinsics: [N x 3 x 3] -> MultiviewOutput (device of the inputs)
        """
        cfg = self.config
        num_views = images.shape[0]
        if num_views < 2:
            raise ValueError(f"MultiviewModel needs at least 2 views, got images {tuple(images.shape)}")
        feature_grid = self.backbone(images)
        points, feats, valid = feature_pointcloud(feature_grid, depth, intrinsics, cfg.pointcloud)
        pairs = make_pairs(num_views, cfg.pair_mode, cfg.window).to(images.device)
        corr = match_pairs(feats, valid, pairs, config=cfg.matching)
        steps = [self.register(corr, points, num_views, generator)]
        for spatial_weight in cfg.gart_schedule:
            refined = gart_correspondences(
                feats, points, valid, steps[-1].world_from_cam, pairs, spatial_weight, cfg.matching
            )
            steps.append(self.register(refined, points, num_views, generator))
        loss = sum(s.loss_pairwise.mean() + s.loss_sync.mean() for s in steps)
        logger.debug(
            "multiview: %d views, %d pairs, %d steps, mean confidence %s",
            num_views, len(pairs), len(steps), [round(float(s.confidence.detach().mean()), 3) for s in steps],
        )
        return MultiviewOutput(steps[-1].world_from_cam, steps, loss, points, valid)
