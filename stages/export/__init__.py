"""Export stage: poses (estimated or ground truth) as TUM/ETH3D, COLMAP, nerfstudio and ScanNet files, fused meshes and Rerun recordings.

Importing the package imports no pycolmap or OpenCV: :func:`export_sequence` is loaded on first use.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from stages.common.lazy import lazy_exports

from .config import ExportFormat, MeshConfig
from .inputs import PosedFrames, join_frames_and_poses, poses_from_ground_truth

if TYPE_CHECKING:
    from .export import export_sequence

__all__ = ["ExportFormat", "MeshConfig", "PosedFrames", "export_sequence", "join_frames_and_poses", "poses_from_ground_truth"]

__getattr__, __dir__ = lazy_exports(__name__, {"export_sequence": ".export"}, globals())
