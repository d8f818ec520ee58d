"""Export stage: poses (estimated or ground truth) as TUM/ETH3D, COLMAP, nerfstudio and ScanNet files, fused meshes and Rerun recordings."""

from .export import ExportFormat, export_sequence
from .inputs import PosedFrames, join_frames_and_poses, poses_from_ground_truth
from .mesh import MeshConfig

__all__ = ["ExportFormat", "MeshConfig", "PosedFrames", "export_sequence", "join_frames_and_poses", "poses_from_ground_truth"]
