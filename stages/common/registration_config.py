"""Settings of pairwise registration (:mod:`stages.common.registration`), in a module of their own so that
reading or building them imports neither torch nor syncmatch (the methods that make syncmatch's configs
import it when called)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import syncmatch


@dataclass
class RegistrationConfig:
    """Matching, robust fitting and acceptance of one pair.

    A pair is accepted with at least ``min_inliers`` hard inliers that are at least ``min_inlier_ratio`` of
    its matches and whose median residual is below ``max_residual_m``. Its synchronization confidence is
    the summed ratio-test weight of its inliers over ``full_confidence_weight`` (capped at 1).
    """

    ratio: float = 0.85
    mutual: bool = True
    top_k: int = 500
    hypotheses: int = 128
    second_round_hypotheses: int = 128
    inlier_scale_m: float = 0.05
    inlier_base_m: float = 0.02
    inlier_depth_slope: float = 0.01
    refits: int = 2
    min_inliers: int = 20
    min_inlier_ratio: float = 0.15
    max_residual_m: float = 0.05
    full_confidence_weight: float = 60.0
    batch_pairs: int = 16

    def ransac(self) -> syncmatch.RansacConfig:
        import syncmatch

        return syncmatch.RansacConfig(num_hypotheses=self.hypotheses, second_round_hypotheses=self.second_round_hypotheses,
                            second_round_seeds=4, inlier_scale=self.inlier_scale_m, pairs_per_batch=self.batch_pairs)

    def inliers(self) -> syncmatch.InlierConfig:
        import syncmatch

        return syncmatch.InlierConfig(base_m=self.inlier_base_m, depth_slope=self.inlier_depth_slope, refits=self.refits)

    def matching(self, spatial_weight: float) -> syncmatch.RaggedMatchConfig:
        import syncmatch

        return syncmatch.RaggedMatchConfig(ratio=self.ratio, mutual=self.mutual, top_k=self.top_k, spatial_weight=spatial_weight)
