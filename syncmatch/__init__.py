"""SyncMatch as a library (El Banani et al., WACV 2023): pure torch, no file IO except checkpoints.

Conventions: 4x4 float64 poses acting on column vectors, named `a_from_b`; pairwise transforms
are `cam_i_from_cam_j`; synchronizers return `world_from_cam` with view 0 as the world.
"""

from .backbone import OUTPUT_STRIDE, BackboneConfig, ResNetBackbone
from .checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from .confidence import mean_confidence, threshold_confidence
from .correspondence import Correspondences, MatchConfig, knn_top2, match_pairs, ratio_matches
from .geometry import (
    anchor_to_first,
    axis_angle_to_matrix,
    invert_transform,
    make_transform,
    polar_rotation,
    pose_errors,
    project_to_so3,
    random_rotation,
    relative_transforms,
    rotation_error_deg,
    transform_points,
)
from .graph_sync import (
    RobustSyncConfig,
    RobustSyncResult,
    BRIDGE_STEPS,
    bridge_components,
    component_bridges,
    connected_components,
    pair_residuals,
    place_components,
    robust_synchronize,
    synchronize_graph,
)
from .losses import pairwise_loss, registration_loss, synchronized_loss
from .model import MultiviewConfig, MultiviewModel, MultiviewOutput, PairMode, StepOutput, SyncMethod, make_pairs
from .pointcloud import PointCloudConfig, feature_pointcloud
from .procrustes import weighted_procrustes
from .ragged import RaggedMatchConfig, RaggedMatches, match_ragged
from .ransac import (
    TRAIN_RANSAC,
    InlierConfig,
    RansacConfig,
    RansacResult,
    soft_inlier_scores,
    wp_ransac,
    wp_ransac_inliers,
)
from .refinement import gart_correspondences
from .sparse_sync import block_banded_cholesky, block_banded_solve, synchronize_sparse
from .synchronization import (
    SyncConfig,
    SynchronizationError,
    SyncResult,
    block_matrix,
    choose_num_squarings,
    solve_translations_dense,
    synchronize,
    synchronize_chain,
    synchronize_eig,
)

import types as _types

__all__ = sorted(n for n, v in globals().items() if not n.startswith("_") and not isinstance(v, _types.ModuleType))
