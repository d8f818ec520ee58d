"""Relative-pose factors for the bundle adjustment: measured ``cam_b_from_cam_a`` between two frames with an
information matrix, as the edges of a pose graph (Open3D's multiway registration, ORB-SLAM's essential graph)
but optimised together with the reprojection and depth terms of the feature tracks.

Residual of a factor (a, b, M = measured cam_b_from_cam_a) at poses C (cam_from_world):

    E = C_b C_a^-1 M^-1,   r = (rotation vector of E, translation of E)            (a 6-vector)

the left error of the relative pose, in frame b's camera, as Open3D's odometry defines its twist (rotation
first) and its information matrix. Whitened: r_w = L^T r with information = L L^T. With the bundle's left
increments (omega, v) (C' = [exp(omega), v] C), to first order in E near the identity,
d r / d delta_b = I and d r / d delta_a = -Ad(M), Ad(M) (omega, v) = (R_M omega, R_M v + t_M x R_M omega).
The Levenberg-Marquardt step accepts a step only on the exact cost, so the first-order Jacobian only costs
an iteration where E is far from the identity.

Shapes: E factors.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation


@dataclass
class PoseFactors:
    """a, b: [E] int frames; cam_b_from_cam_a: [E x 4 x 4]; information: [E x 6 x 6] symmetric positive
    definite, on r = (rotation vector, translation) of the left error (module docstring), already divided
    by the noise (a residual of one sigma costs 1). noise_m: the per-axis translation noise the information
    was scaled to, where it was estimated from the data (None: fixed weights). far: alignments refused for
    moving the starting relative pose too far, as (a, b, cam_b_from_cam_a [4 x 4]): no factors, only
    witnesses for the refine stage's step guard."""

    a: np.ndarray
    b: np.ndarray
    cam_b_from_cam_a: np.ndarray
    information: np.ndarray
    noise_m: float | None = None
    group: np.ndarray | None = None
    far: list[tuple[int, int, np.ndarray]] | None = None

    def __post_init__(self) -> None:
        self.a = np.asarray(self.a, dtype=np.int64).reshape(-1)
        self.b = np.asarray(self.b, dtype=np.int64).reshape(-1)
        e = len(self.a)
        self.cam_b_from_cam_a = np.asarray(self.cam_b_from_cam_a, dtype=np.float64).reshape(e, 4, 4)
        self.information = np.asarray(self.information, dtype=np.float64).reshape(e, 6, 6)
        if len(self.b) != e:
            raise ValueError(f"pose factors: {e} first frames but {len(self.b)} second frames")
        self.group = np.zeros(e, dtype=np.int64) if self.group is None else np.asarray(self.group, np.int64).reshape(-1)
        if len(self.group) != e:
            raise ValueError(f"pose factors: {e} factors but {len(self.group)} groups")
        self.far = [] if self.far is None else list(self.far)

    def __len__(self) -> int:
        return len(self.a)

    def subset(self, keep: np.ndarray) -> PoseFactors:
        return PoseFactors(self.a[keep], self.b[keep], self.cam_b_from_cam_a[keep], self.information[keep],
                           self.noise_m, self.group[keep], self.far)

    @staticmethod
    def empty(far: list[tuple[int, int, np.ndarray]] | None = None) -> PoseFactors:
        return PoseFactors(np.zeros(0), np.zeros(0), np.zeros((0, 4, 4)), np.zeros((0, 6, 6)), far=far)


def triangle_closures(factors: PoseFactors) -> np.ndarray:
    """[T x 4 x 4] M_xz^-1 M_yz M_xy over the triangles of the factors: edges (x, y), (y, z) and (x, z) all
    present within one group (identity for consistent measurements; T may be 0)."""
    found = []
    for group in np.unique(factors.group):
        members = np.flatnonzero(factors.group == group)
        index = {(int(factors.a[e]), int(factors.b[e])): int(e) for e in members}
        after: dict[int, list[int]] = {}
        for x, y in index:
            after.setdefault(x, []).append(y)
        found += [(index[(x, y)], index[(y, z)], index[(x, z)])
                  for x, ys in after.items() for y in ys for z in after.get(y, ()) if (x, z) in index]
    if not found:
        return np.zeros((0, 4, 4))
    xy, yz, xz = (np.array(t) for t in zip(*found))
    M = factors.cam_b_from_cam_a
    return np.linalg.inv(M[xz]) @ M[yz] @ M[xy]


def whitening(information: np.ndarray) -> np.ndarray:
    """[E x 6 x 6] L^T with information = L L^T (a tiny ridge keeps semi-definite matrices factorable)."""
    ridge = 1e-9 * np.maximum(np.trace(information, axis1=1, axis2=2), 1e-300)[:, None, None] * np.eye(6)
    return np.transpose(np.linalg.cholesky(information + ridge), (0, 2, 1))


def left_errors(cam_from_world_a: np.ndarray, cam_from_world_b: np.ndarray, cam_b_from_cam_a: np.ndarray
                ) -> np.ndarray:
    """[E x 6] (rotation vector, translation) of C_b C_a^-1 M^-1 for [E x 4 x 4] C_a, C_b, M."""
    Ra, ta = cam_from_world_a[:, :3, :3], cam_from_world_a[:, :3, 3]
    Rb, tb = cam_from_world_b[:, :3, :3], cam_from_world_b[:, :3, 3]
    Rm, tm = cam_b_from_cam_a[:, :3, :3], cam_b_from_cam_a[:, :3, 3]
    R_rel = Rb @ np.transpose(Ra, (0, 2, 1))  # C_b C_a^-1
    t_rel = tb - np.einsum("eij,ej->ei", R_rel, ta)
    R_e = R_rel @ np.transpose(Rm, (0, 2, 1))  # ... M^-1
    t_e = t_rel - np.einsum("eij,ej->ei", R_e, tm)
    return np.concatenate([Rotation.from_matrix(R_e).as_rotvec(), t_e], 1)


def adjoint(T: np.ndarray) -> np.ndarray:
    """[E x 6 x 6] Ad(T) on (rotation, translation) twists for [E x 4 x 4] rigid T."""
    R, t = T[:, :3, :3], T[:, :3, 3]
    tx = np.zeros_like(R)
    tx[:, 0, 1], tx[:, 0, 2], tx[:, 1, 2] = -t[:, 2], t[:, 1], -t[:, 0]
    tx[:, 1, 0], tx[:, 2, 0], tx[:, 2, 1] = t[:, 2], -t[:, 1], t[:, 0]
    out = np.zeros((len(T), 6, 6))
    out[:, :3, :3] = R
    out[:, 3:, 3:] = R
    out[:, 3:, :3] = tx @ R
    return out
