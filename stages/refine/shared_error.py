"""Keypoint errors that a whole frame shares, told apart by the dense odometry.

The bundle adjustment treats a frame's keypoints as independent: 500 of them at 0.3 px pin its pose to about
0.01 px. An error they all share does not average out: under quick jerky motion a blurred image shows the
camera where it was on average over the exposure, not at the frame time (a curved path's mean is not its
midpoint), and a rolling shutter skews the image in the same way; all keypoints of the frame then move
together by up to a pixel, which the frame's pose absorbs as a rotation. The held-aside keypoints share that
error too, so the held-aside check cannot see it. The depth images can: the dense odometry between
neighbouring frames then disagrees with the refined poses by far more than its own noise.

Test (ground-truth free): r = the median rotation between the odometry factors and the refined relative
poses, c = the median rotation closure of the factors' triangles (a, a+1, a+2), which is about sqrt(3) times a
factor's own noise. With per-frame errors of s on the poses, r^2 ~ c^2 / 3 + 2 s^2. When r > ``ratio`` c,
s = sqrt((r^2 - c^2 / 3) / 2), in pixels f s, is the keypoints' shared error; the bundle adjustment runs again
with it (:func:`stages.refine.bundle.frame_weights`), so that the odometry sets the frame-to-frame rotation
and the tracks the drift. Measured on the accuracy benchmark's sequences (docs/refinement.md): r / c is 7-10
on fast_motion and real_fast_motion and at most 1.2 on the fifteen others.

The test is only made where the depth images were taken with the colour ones (the refine stage checks the
timestamps and the odometry's own timing estimate, :mod:`stages.refine.factor_timing`): where they are apart,
the odometry measures the depth camera between other instants, and under the same jerky motion that moves
it by tenths of a degree, so the disagreement cannot be laid on the keypoints (real_fast_motion, depth 10 ms
late, and the TUM sample both got worse when it was).

Shapes: E factors.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from .factor_timing import rotation_disagreement
from .pose_factors import PoseFactors, triangle_closures


def rotation_closure(factors: PoseFactors) -> tuple[float | None, int]:
    """(median rotation angle in rad of M_xz^-1 M_yz M_xy over the triangles of edges (x, y), (y, z), (x, z)
    within each group of factors, number of triangles); None when there is none."""
    closure = triangle_closures(factors)
    if not len(closure):
        return None, 0
    angles = np.linalg.norm(Rotation.from_matrix(closure[:, :3, :3]).as_rotvec(), axis=1)
    return float(np.median(angles)), len(angles)


def shared_keypoint_error(factors: PoseFactors, world_from_cam: np.ndarray, focal_px: float, ratio: float,
                          min_triangles: int = 10) -> tuple[float | None, str]:
    """(the keypoints' shared per-frame error in px, or None when the test does not find one; why), module
    docstring. world_from_cam: [N x 4 x 4] the refined poses; focal_px: the cameras' focal length."""
    if not len(factors) or ratio <= 0:
        return None, "no odometry factors"
    closure, triangles = rotation_closure(factors)
    if closure is None or triangles < min_triangles:
        return None, f"{triangles} odometry triangles"
    residual = rotation_disagreement(factors, world_from_cam)
    why = (f"odometry vs poses {np.degrees(residual):.3f} deg, odometry closure {np.degrees(closure):.3f} deg "
           f"on {triangles} triangles")
    if not residual > ratio * closure:
        return None, why
    shared = float(np.sqrt(max(residual**2 - closure**2 / 3.0, 0.0) / 2.0))
    return focal_px * shared, why
