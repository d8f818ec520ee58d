"""Settings of the export stage (formats, mesh fusion), apart from the writers so that reading them imports
neither pycolmap nor OpenCV."""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np

#: Bytes one voxel block holds with the attributes fused here (tsdf, weight: float32; colour: 3 x float32).
BYTES_PER_VOXEL = 4 + 4 + 12


class ExportFormat(str, Enum):
    """Export formats; the layout each writes under ``out_dir`` is in :func:`export_sequence`."""

    TUM = "tum"
    COLMAP = "colmap"
    NERFSTUDIO = "nerfstudio"
    SCANNET = "scannet"
    MESH = "mesh"
    RERUN = "rerun"


@dataclass(frozen=True)
class MeshConfig:
    """TSDF fusion settings. ``voxel_size`` and ``depth_max_m`` in metres."""

    voxel_size: float = 0.01
    depth_max_m: float = 4.0
    block_resolution: int = 8  # voxels per block side
    max_blocks: int = 40_000  # cap on voxel blocks: 40,000 x 512 voxels x 20 B = 0.4 GB
    trunc_voxels: float = 4.0  # truncation distance in voxels
    weight_threshold: float = 1.0  # a voxel needs this much observation weight to make surface
    preview_size: int = 640  # preview picture side, pixels

    def __post_init__(self) -> None:
        if not (np.isfinite(self.voxel_size) and self.voxel_size > 0):
            raise ValueError(f"mesh voxel size must be a positive number of metres, got {self.voxel_size!r}")
        if not self.depth_max_m > 0:
            raise ValueError(f"mesh depth_max_m must be > 0, got {self.depth_max_m!r}")
        if self.max_blocks < 1 or self.block_resolution < 1:
            raise ValueError("mesh max_blocks and block_resolution must be >= 1")

    @property
    def max_bytes(self) -> int:
        """Upper bound of the voxel memory the grid may take."""
        return self.max_blocks * self.block_resolution ** 3 * BYTES_PER_VOXEL
