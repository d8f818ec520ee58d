"""Refine stage library: feature tracks, windowed RGB-D bundle adjustment, a ground-truth-free holdout check.

- :func:`build_tracks` links pairwise inlier matches into multi-view tracks.
- :func:`bundle_adjust` refines poses with reprojection residuals plus a depth prior, window by window.
- :func:`split_holdout` / :func:`holdout_error` keep tracks aside and score poses on them, so the stage
  can keep the refined poses only when they help.

Importing the package imports no scipy: everything but :class:`BundleConfig` is loaded on first use.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from stages.common.lazy import lazy_exports

from .config import BundleConfig

if TYPE_CHECKING:
    from .bundle import BundleResult, bundle_adjust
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

__getattr__, __dir__ = lazy_exports(__name__, {
    "BundleResult": ".bundle",
    "bundle_adjust": ".bundle",
    "holdout_error": ".holdout",
    "split_holdout": ".holdout",
    "Tracks": ".tracks",
    "build_tracks": ".tracks",
}, globals())
