"""Settings of the match stage, in a module of their own so that reading or building them imports neither
torch, scipy nor syncmatch."""

from __future__ import annotations

from dataclasses import dataclass, field

from stages.common.registration_config import RegistrationConfig

from .candidates import CandidateConfig


@dataclass
class GeometricConfig:
    """Which pairs get a second chance, how clouds are made and aligned, and when a result counts."""

    enabled: bool = True
    max_gap: int = 2  # only pairs |i - j| <= max_gap (geometry from a rough start needs overlap)
    max_per_frame: int = 2  # attempts per frame: the cost stays linear in the sequence length
    max_pixels: int = 20000  # depth pixels sampled per frame (on a regular grid)
    min_depth_m: float = 0.2
    max_depth_m: float = 5.0
    voxels_m: tuple[float, ...] = (0.08, 0.04, 0.02)  # ICP levels, coarse to fine
    iterations: int = 12  # per level
    max_icp_points: int = 3000  # source points per ICP level (a regular subset; the target keeps all)
    converged_step: float = 1e-5  # ICP stops when the update (rad, m) is smaller
    normal_neighbours: int = 12
    min_points: int = 300  # per cloud at the finest level
    min_fitness: float = 0.4  # share of source points with a target point within 2 voxels
    max_rmse_m: float = 0.025
    plane_distance_m: float = 0.03
    min_off_plane_inliers: int = 150
    min_off_plane_share: float = 0.2  # of the inliers
    min_rotation_conditioning: float = 0.02  # smallest / largest eigenvalue of each information block
    min_translation_conditioning: float = 0.02
    basin_shift_m: float = 0.1  # ICP restarted this far along the weakest translation direction, both ways,
    basin_tolerance_m: float = 0.02  # must come back within this of the result
    agreement_min_matches: int = 8  # below this many appearance matches there is nothing to agree with
    min_agreement: float = 0.5
    confidence: float = 0.3

    def __post_init__(self) -> None:
        self.voxels_m = tuple(float(v) for v in self.voxels_m)


@dataclass
class MatchStageConfig:
    candidates: CandidateConfig = field(default_factory=CandidateConfig)
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    geometric: GeometricConfig = field(default_factory=GeometricConfig)
    chunk_pairs: int = 256  # pairs per progress step
