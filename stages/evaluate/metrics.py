"""Trajectory error metrics on synchronised pose lists (same length, same timestamps)."""

from __future__ import annotations

import numpy as np

from .alignment import Similarity, umeyama_alignment


def rotation_angle(rotation: np.ndarray) -> np.ndarray:
    """rotation: [N x 3 x 3] -> [N] angles in radians (stable near 0 and pi)."""
    R = np.asarray(rotation, dtype=np.float64)
    cos = (np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0
    axis = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1)
    sin = np.linalg.norm(axis, axis=1) / 2.0
    return np.arctan2(sin, cos)


def absolute_trajectory_error(
    gt_positions: np.ndarray, est_positions: np.ndarray, with_scale: bool
) -> tuple[float, Similarity]:
    """RMSE (metres) of ||gt_i - T(est_i)|| after the Umeyama alignment T of est onto gt.

    Args:
        gt_positions, est_positions: [N x 3] camera centres at the same timestamps.
        with_scale: Sim(3) alignment if True, SE(3) otherwise.
    """
    align = umeyama_alignment(est_positions, gt_positions, with_scale)
    residual = np.asarray(gt_positions) - align.apply(est_positions)
    return float(np.sqrt(np.mean(np.sum(residual**2, axis=1)))), align


def relative_pose_errors(
    gt_first: np.ndarray, gt_second: np.ndarray, est_first: np.ndarray, est_second: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per-pair relative pose errors E = (gt_i^-1 gt_j)^-1 (est_i^-1 est_j), alignment-free.

    Args:
        gt_first, gt_second, est_first, est_second: [M x 4 x 4] world_from_cam of the pairs' two frames.

    Returns:
        translation errors [M] (metres, ||t(E)||) and rotation errors [M] (radians, angle of R(E)).
    """
    def relative(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return np.linalg.inv(a) @ b

    error = np.linalg.inv(relative(gt_first, gt_second)) @ relative(est_first, est_second)
    return np.linalg.norm(error[:, :3, 3], axis=1), rotation_angle(error[:, :3, :3])


def project_to_so3(matrix: np.ndarray) -> np.ndarray:
    """The rotation nearest (Frobenius) to a [3 x 3] matrix, by SVD with the determinant fixed to +1."""
    U, _, Vt = np.linalg.svd(np.asarray(matrix, dtype=np.float64))
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    return U @ S @ Vt


def rotation_errors(gt_rotations: np.ndarray, est_rotations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Absolute rotation errors after one rotation alignment.

    The alignment is the chordal L2 mean of R_gt,i R_est,i^T projected to SO(3) -- the rotation A that
    minimises sum_i ||R_gt,i - A R_est,i||_F^2 -- so an estimate in a rotated world frame has no error.

    Args:
        gt_rotations, est_rotations: [N x 3 x 3] camera-to-world rotations at the same timestamps.

    Returns:
        angles [N] (radians, angle of R_gt,i^T A R_est,i) and the alignment A [3 x 3].
    """
    gt = np.asarray(gt_rotations, dtype=np.float64)
    est = np.asarray(est_rotations, dtype=np.float64)
    align = project_to_so3(np.einsum("nij,nkj->ik", gt, est) / len(gt))
    error = np.swapaxes(gt, 1, 2) @ align @ est
    return rotation_angle(error), align


def trivial_ate(gt_positions: np.ndarray) -> float:
    """SE(3) ATE (metres) of a camera that never moves: the RMS distance of the true camera centres from
    their mean (the best a single held pose can score after alignment). Small on sequences that mostly
    rotate, where a useless estimate can pass an ATE threshold."""
    p = np.asarray(gt_positions, dtype=np.float64)
    return float(np.sqrt(np.mean(np.sum((p - p.mean(axis=0)) ** 2, axis=1))))
