"""Refine stage library: feature tracks, windowed RGB-D bundle adjustment, a ground-truth-free holdout check.

- :func:`build_tracks` links pairwise inlier matches into multi-view tracks.
- :func:`bundle_adjust` refines poses with reprojection residuals plus a depth prior, window by window.
- :func:`split_holdout` / :func:`holdout_error` keep tracks aside and score poses on them, so the stage
  can keep the refined poses only when they help.
"""

from .bundle import BundleConfig, BundleResult, bundle_adjust
from .holdout import holdout_error, split_holdout
from .tracks import Tracks, build_tracks

__all__ = [
    "BundleConfig",
    "BundleResult",
    "Tracks",
    "build_tracks",
    "bundle_adjust",
    "holdout_error",
    "split_holdout",
]
