"""The features stage: keypoints with descriptors lifted to 3D by the depth map, per frame, per sequence.

Backends: ``rootsift`` (OpenCV SIFT + RootSIFT, adaptive contrast threshold) and ``syncmatch`` (the
library's learned dense features). Both write the same feature store (stages.common.feature_store), so
matching, registration, synchronization and refinement are shared.
"""

from .config import FeatureConfig
from .extract import extract_sequence
from .rootsift import detect_lifted, rootsift

__all__ = ["FeatureConfig", "detect_lifted", "extract_sequence", "rootsift"]
