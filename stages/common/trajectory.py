"""Trajectories: TUM-format IO, quaternion conversion and SE(3) interpolation in time.

A trajectory is a pair (timestamps [N] float64 seconds, world_from_cam [N x 4 x 4] float64).
TUM lines are ``timestamp tx ty tz qx qy qz qw``: world_from_cam with the quaternion scalar last.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError

QUATERNION_NORM_TOLERANCE = 1e-2  # TUM files print 4 decimals, so unit norms are off by ~1e-4


@dataclass(frozen=True)
class Trajectory:
    """timestamps: [N] float64 seconds, strictly increasing; world_from_cam: [N x 4 x 4] float64."""

    timestamps: np.ndarray
    world_from_cam: np.ndarray

    def __post_init__(self) -> None:
        if self.timestamps.ndim != 1 or self.world_from_cam.shape != (len(self.timestamps), 4, 4):
            raise ValueError(
                f"trajectory shapes disagree: timestamps {self.timestamps.shape}, poses {self.world_from_cam.shape}"
            )

    def __len__(self) -> int:
        return len(self.timestamps)


def quat_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternions [..., 4] (x, y, z, w) -> rotation matrices [..., 3, 3]."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def matrix_to_quat_xyzw(rotation: np.ndarray) -> np.ndarray:
    """Rotation matrices [..., 3, 3] -> unit quaternions [..., 4] (x, y, z, w) with w >= 0."""
    R = np.asarray(rotation, dtype=np.float64)
    batch = R.shape[:-2]
    R = R.reshape(-1, 3, 3)
    # Solve for the largest of (w, x, y, z) first for numerical stability (Shepperd's method).
    diag = np.stack([np.trace(R, axis1=1, axis2=2), R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]], -1)
    pick = np.argmax(diag, axis=1)
    q = np.empty((len(R), 4))
    for i, (m, k) in enumerate(zip(R, pick)):
        if k == 0:
            s = np.sqrt(max(1.0 + m[0, 0] + m[1, 1] + m[2, 2], 1e-300)) * 2
            q[i] = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4]
        elif k == 1:
            s = np.sqrt(max(1.0 + m[0, 0] - m[1, 1] - m[2, 2], 1e-300)) * 2
            q[i] = [s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
        elif k == 2:
            s = np.sqrt(max(1.0 + m[1, 1] - m[0, 0] - m[2, 2], 1e-300)) * 2
            q[i] = [(m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
        else:
            s = np.sqrt(max(1.0 + m[2, 2] - m[0, 0] - m[1, 1], 1e-300)) * 2
            q[i] = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4, (m[1, 0] - m[0, 1]) / s]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1
    return q.reshape(*batch, 4)


def pose_from_tum(values: np.ndarray) -> np.ndarray:
    """[N x 7] (tx ty tz qx qy qz qw) -> [N x 4 x 4] world_from_cam."""
    values = np.asarray(values, dtype=np.float64)
    out = np.tile(np.eye(4), (len(values), 1, 1))
    out[:, :3, :3] = quat_xyzw_to_matrix(values[:, 3:7])
    out[:, :3, 3] = values[:, :3]
    return out


def pose_to_tum(world_from_cam: np.ndarray) -> np.ndarray:
    """[N x 4 x 4] world_from_cam -> [N x 7] (tx ty tz qx qy qz qw)."""
    T = np.asarray(world_from_cam, dtype=np.float64)
    return np.concatenate([T[:, :3, 3], matrix_to_quat_xyzw(T[:, :3, :3])], axis=1)


def read_tum_trajectory(path: str | os.PathLike[str]) -> Trajectory:
    """Read a TUM trajectory file (``#`` comments allowed); sorts nothing, validates everything.

    Raises:
        InputError: unreadable file, a line without 8 numbers, NaN/inf values, a quaternion whose norm
            is not 1 (within 1e-2), or timestamps that are not strictly increasing.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="strict")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, f"cannot read trajectory: {exc}") from exc
    stamps, values, line_numbers = [], [], []
    for lineno, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) != 8:
            raise InputError(path, f"line {lineno}: expected 8 values 'timestamp tx ty tz qx qy qz qw', got {len(parts)}")
        try:
            numbers = [float(p) for p in parts]
        except ValueError:
            raise InputError(path, f"line {lineno}: not a number in {line!r}") from None
        if not np.all(np.isfinite(numbers)):
            raise InputError(path, f"line {lineno}: NaN or infinite value")
        norm = float(np.linalg.norm(numbers[4:8]))
        if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
            raise InputError(path, f"line {lineno}: quaternion norm {norm:.4f} is not 1")
        stamps.append(numbers[0])
        values.append(numbers[1:])
        line_numbers.append(lineno)
    if not stamps:
        raise InputError(path, "no poses in trajectory file")
    ts = np.asarray(stamps)
    bad = np.flatnonzero(np.diff(ts) <= 0)
    if len(bad):
        k = int(bad[0])
        raise InputError(path, f"line {line_numbers[k + 1]}: timestamps not strictly increasing "
                         f"({ts[k]} on line {line_numbers[k]}, then {ts[k + 1]})")
    return Trajectory(ts, pose_from_tum(np.asarray(values)))


def format_tum_trajectory(traj: Trajectory) -> str:
    """TUM text for a trajectory, one ``timestamp tx ty tz qx qy qz qw`` line per pose."""
    rows = pose_to_tum(traj.world_from_cam)
    return "".join(
        f"{t:.6f} " + " ".join(f"{v:.9f}" for v in row) + "\n" for t, row in zip(traj.timestamps, rows)
    )


def _slerp(q0: np.ndarray, q1: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Spherical interpolation of unit quaternions q0, q1 [M x 4] at alpha [M]."""
    dot = np.sum(q0 * q1, axis=1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)
    dot = np.abs(dot).clip(-1.0, 1.0)
    theta = np.arccos(dot)
    small = theta < 1e-8
    sin_t = np.where(small, 1.0, np.sin(theta))
    w0 = np.where(small, 1 - alpha, np.sin((1 - alpha) * theta) / sin_t)
    w1 = np.where(small, alpha, np.sin(alpha * theta) / sin_t)
    q = w0[:, None] * q0 + w1[:, None] * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def interpolate_trajectory(
    traj: Trajectory,
    query_timestamps: np.ndarray,
    max_gap: float | None = None,
    hold_ends: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Poses at ``query_timestamps`` [M]: linear in position, slerp in rotation.

    Args:
        max_gap: if set, a query whose two bracketing samples are more than ``max_gap`` seconds apart is
            invalid (ETH3D drops ground truth where its samples are more than 1/75 s apart).
        hold_ends: queries before the first / after the last sample take the first / last pose
            (ETH3D holds an estimate past its ends); otherwise they are invalid.

    Returns:
        world_from_cam [M x 4 x 4] (NaN where invalid) and valid [M] bool.
    """
    q_ts = np.asarray(query_timestamps, dtype=np.float64)
    ts = traj.timestamps
    out = np.full((len(q_ts), 4, 4), np.nan)
    valid = np.zeros(len(q_ts), dtype=bool)
    if len(ts) == 0 or len(q_ts) == 0:
        return out, valid
    exact_tol = 1e-9
    hi = np.searchsorted(ts, q_ts, side="left").clip(0, len(ts) - 1)
    lo = (hi - 1).clip(0, len(ts) - 1)
    exact = np.abs(ts[hi] - q_ts) <= exact_tol
    lo = np.where(exact, hi, lo)
    before = (q_ts < ts[0] - exact_tol)
    after = (q_ts > ts[-1] + exact_tol)
    inside = ~before & ~after
    gap = ts[hi] - ts[lo]
    ok = inside.copy()
    if max_gap is not None:
        ok &= exact | (gap <= max_gap)
    alpha = np.where(gap > 0, (q_ts - ts[lo]) / np.where(gap > 0, gap, 1.0), 0.0).clip(0, 1)
    quats = matrix_to_quat_xyzw(traj.world_from_cam[:, :3, :3])
    idx = np.flatnonzero(ok)
    if len(idx):
        q = _slerp(quats[lo[idx]], quats[hi[idx]], alpha[idx])
        t = (1 - alpha[idx, None]) * traj.world_from_cam[lo[idx], :3, 3] + alpha[idx, None] * traj.world_from_cam[hi[idx], :3, 3]
        out[idx] = np.eye(4)
        out[idx, :3, :3] = quat_xyzw_to_matrix(q)
        out[idx, :3, 3] = t
        valid[idx] = True
    if hold_ends:
        out[before] = traj.world_from_cam[0]
        out[after] = traj.world_from_cam[-1]
        valid[before | after] = True
    return out, valid
