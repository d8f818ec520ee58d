"""Helpers shared by several stages: input errors, trajectories, progress bars."""

from .errors import InputError
from .trajectory import (
    Trajectory,
    format_tum_trajectory,
    interpolate_trajectory,
    matrix_to_quat_xyzw,
    pose_from_tum,
    pose_to_tum,
    quat_xyzw_to_matrix,
    read_tum_trajectory,
)

__all__ = [
    "InputError",
    "Trajectory",
    "format_tum_trajectory",
    "interpolate_trajectory",
    "matrix_to_quat_xyzw",
    "pose_from_tum",
    "pose_to_tum",
    "quat_xyzw_to_matrix",
    "read_tum_trajectory",
]
