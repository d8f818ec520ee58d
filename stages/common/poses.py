"""Building a poses manifest from arrays, refusing anything that is not a finite rigid transform."""

from __future__ import annotations

import numpy as np

from .trajectory import Trajectory, interpolate_trajectory

RIGID_TOLERANCE = 1e-5


def invert_rigid(T: np.ndarray) -> np.ndarray:
    """[... x 4 x 4] rigid transforms -> their inverses."""
    out = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def check_rigid(world_from_cam: np.ndarray, what: str) -> None:
    """Raise ValueError unless every [N x 4 x 4] pose is finite with an orthonormal, det +1 rotation."""
    poses = np.asarray(world_from_cam, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"{what}: poses must be [N x 4 x 4], got {poses.shape}")
    bad = ~np.isfinite(poses).all(axis=(1, 2))
    rot = poses[:, :3, :3]
    with np.errstate(invalid="ignore"):
        ortho = np.abs(rot.transpose(0, 2, 1) @ rot - np.eye(3)).max(axis=(1, 2))
        det = np.linalg.det(np.where(bad[:, None, None], np.eye(3), rot))
    bottom = np.abs(poses[:, 3] - np.array([0, 0, 0, 1.0])).max(axis=1)
    bad |= ~(ortho < RIGID_TOLERANCE) | ~(np.abs(det - 1) < RIGID_TOLERANCE) | ~(bottom < RIGID_TOLERANCE)
    if bad.any():
        raise ValueError(f"{what}: {int(bad.sum())} poses are not finite rigid transforms (first: frame {int(np.flatnonzero(bad)[0])})")


def orthonormalize(world_from_cam: np.ndarray) -> np.ndarray:
    """Project each rotation to SO(3) (float32 storage and solvers leave ~1e-7 drift)."""
    out = np.array(world_from_cam, dtype=np.float64)
    u, _, vt = np.linalg.svd(out[:, :3, :3])
    d = np.sign(np.linalg.det(u @ vt))
    u[:, :, 2] *= d[:, None]
    out[:, :3, :3] = u @ vt
    out[:, 3] = [0, 0, 0, 1]
    return out


def pose_rows(sequence: str, frame_index: np.ndarray, timestamps: np.ndarray, world_from_cam: np.ndarray, method: str,
              pass_: int, confidence: np.ndarray, pose_kind: list[str]) -> list[dict]:
    """Rows of the poses manifest (checked first: no NaN or non-rigid pose is ever written)."""
    check_rigid(world_from_cam, sequence)
    return [{"sequence": sequence, "frame_index": int(f), "timestamp": float(t), "world_from_cam": p.reshape(16).tolist(),
             "method": method, "pass": pass_, "confidence": float(c), "pose_kind": k}
            for f, t, p, c, k in zip(frame_index, timestamps, world_from_cam, confidence, pose_kind)]


def interpolate_missing(world_from_cam: np.ndarray, timestamps: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Poses [N x 4 x 4] with every frame not ``known`` [N] bool interpolated in time between the known
    ones (slerp + linear, held past the ends). Needs at least one known frame."""
    out = np.array(world_from_cam, dtype=np.float64)
    missing = np.flatnonzero(~known)
    if len(missing):
        ts = np.asarray(timestamps, dtype=np.float64)
        out[missing], _ = interpolate_trajectory(Trajectory(ts[known], out[known]), ts[missing], hold_ends=True)
    return out
