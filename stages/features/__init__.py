"""The features stage: keypoints with descriptors lifted to 3D by the depth map, per frame, per sequence.

Backends: ``rootsift`` (OpenCV SIFT + RootSIFT, adaptive contrast threshold) and ``syncmatch`` (the
library's learned dense features). Both write the same feature store (stages.common.feature_store), so
matching, registration, synchronization and refinement are shared.

Importing the package imports no torch or syncmatch: :func:`extract_sequence` is loaded on first use.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from stages.common.lazy import lazy_exports

from .config import FeatureConfig
# Eager: the function ``rootsift`` shares its name with its submodule, which a lazy lookup would return.
from .rootsift import detect_lifted, rootsift

if TYPE_CHECKING:
    from .extract import extract_sequence

__all__ = ["FeatureConfig", "detect_lifted", "extract_sequence", "rootsift"]

__getattr__, __dir__ = lazy_exports(__name__, {"extract_sequence": ".extract"}, globals())
