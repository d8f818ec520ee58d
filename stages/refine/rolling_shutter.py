"""A rolling-shutter colour camera in the keypoint residuals: each image row is seen at its own time.

A rolling shutter reads the rows one after the other: row v of frame f is seen at
t_f + phi_v r, phi_v = v / (H - 1) - 0.5 (the middle row at the timestamp, as the ground truth and the
synthetic sensor have it), r the readout time from the top row to the bottom one. In between the camera
moves with the frame's body velocity xi_f = (omega, v) (per second, in the camera frame, as
:func:`body_velocity` estimates it from the neighbouring poses):
world_from_cam(t + s) = world_from_cam(t) exp(s xi), so a point p in the camera at t_f is, to first order,

    p_s = p - s (omega x p) - s v,    s = phi_v r

at the row where it was seen. Under fast rotation this is pixels (45 deg/s and r = 25 ms: 1.1 deg between
the top and the bottom row), not one of the frame's poses can explain it, and the pose that fits best drifts
with where the keypoints happen to lie. The readout r is estimated with the poses (the bundle adjustment
solves for it with the poses and points, one more unknown that every observation sees); it is observable
only where the camera turns or moves within a frame time. The velocities are re-estimated from the current
poses after every step.

Shapes: O observations, N frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from stages.common.poses import invert_rigid


@dataclass
class RollingShutter:
    """velocity: [N x 6] body twists per second (rotation vector, translation); row_span: [N] image height
    minus one (pixels); readout_s: the readout time to start from; estimate: whether to estimate it (else
    held); max_readout_s: the estimate is kept within [0, max_readout_s] (the rows read from the top down);
    timestamps: [N] s; when given, the bundle adjustment re-estimates the velocities from its current poses
    after every step (the initial ones carry the initial poses' errors: 0.3 deg between frames 33 ms apart is
    9 deg/s)."""

    velocity: np.ndarray
    row_span: np.ndarray
    readout_s: float = 0.0
    estimate: bool = True
    max_readout_s: float = 0.05
    timestamps: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.velocity = np.asarray(self.velocity, dtype=np.float64)
        self.row_span = np.asarray(self.row_span, dtype=np.float64)
        n = len(self.velocity)
        if self.velocity.shape != (n, 6) or self.row_span.shape != (n,):
            raise ValueError(f"rolling shutter: velocity must be [N x 6] and row_span [N], got "
                             f"{self.velocity.shape} and {self.row_span.shape}")
        if not (np.isfinite(self.velocity).all() and (self.row_span > 0).all()):
            raise ValueError("rolling shutter: velocities must be finite and row spans > 0")
        if not 0.0 <= self.readout_s <= self.max_readout_s:
            raise ValueError(f"rolling shutter: readout {self.readout_s} s outside [0, {self.max_readout_s}]")
        if self.timestamps is not None:
            self.timestamps = np.asarray(self.timestamps, dtype=np.float64)
            if self.timestamps.shape != (n,):
                raise ValueError(f"rolling shutter: timestamps must be [{n}], got {self.timestamps.shape}")

    def window(self, start: int, stop: int) -> RollingShutter:
        """The frames [start, stop) (indices local to them)."""
        return RollingShutter(self.velocity[start:stop], self.row_span[start:stop], self.readout_s, self.estimate,
                              self.max_readout_s, None if self.timestamps is None else self.timestamps[start:stop])

    def shift_px(self, focal_px: float) -> float:
        """How far the top and bottom rows move against the middle one at the readout, for the median angular
        speed of the frames (pixels): what modelling the shutter can change."""
        speed = float(np.median(np.linalg.norm(self.velocity[:, :3], axis=1))) if len(self.velocity) else 0.0
        return 0.5 * abs(self.readout_s) * speed * float(focal_px)

    def with_readout(self, readout_s: float, estimate: bool | None = None) -> RollingShutter:
        """The same shutter with another readout (and, when given, estimate flag)."""
        return RollingShutter(self.velocity, self.row_span, readout_s, self.estimate if estimate is None else estimate,
                              self.max_readout_s, self.timestamps)


def body_velocity(world_from_cam: np.ndarray, timestamps: np.ndarray) -> np.ndarray:
    """[N x 6] body twists per second (rotation vector, translation in the camera frame) from the
    neighbouring poses (central differences; one-sided at the ends; 0 for a single frame).

    world_from_cam: [N x 4 x 4]; timestamps: [N] s."""
    n = len(world_from_cam)
    out = np.zeros((n, 6))
    if n < 2:
        return out
    a = np.clip(np.arange(n) - 1, 0, n - 1)
    b = np.clip(np.arange(n) + 1, 0, n - 1)
    rel = invert_rigid(world_from_cam[a]) @ world_from_cam[b]  # cam_a_from_cam_b
    dt = np.asarray(timestamps, dtype=np.float64)[b] - np.asarray(timestamps, dtype=np.float64)[a]
    dt = np.where(np.abs(dt) > 1e-9, dt, np.inf)
    out[:, :3] = Rotation.from_matrix(rel[:, :3, :3]).as_rotvec() / dt[:, None]
    out[:, 3:] = rel[:, :3, 3] / dt[:, None]
    return out


def row_phase(rows: np.ndarray, row_span: np.ndarray) -> np.ndarray:
    """[O] phi = v / (H - 1) - 0.5 of each observation's image row v [O] (row_span [O] = H - 1)."""
    return np.asarray(rows, dtype=np.float64) / row_span - 0.5


def motion_during_readout(p: np.ndarray, velocity: np.ndarray, phase: np.ndarray) -> np.ndarray:
    """[O x 3] d p_s / d r: how a camera point p [O x 3] moves per second of readout at its row's phase [O],
    -phi (omega x p + v), with velocity [O x 6] the observation's frame's body twist per second."""
    return -phase[:, None] * (np.cross(velocity[:, :3], p) + velocity[:, 3:])


def shutter_points(p: np.ndarray, velocity: np.ndarray, phase: np.ndarray, readout_s: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Camera points at their rows' times, p_s [O x 3], and d p_s / d p [O x 3 x 3] = I - s [omega]x."""
    s = readout_s * phase
    p_s = p + readout_s * motion_during_readout(p, velocity, phase)
    a = s[:, None] * velocity[:, :3]
    d = np.tile(np.eye(3), (len(p), 1, 1))
    d[:, 0, 1], d[:, 0, 2] = a[:, 2], -a[:, 1]
    d[:, 1, 0], d[:, 1, 2] = -a[:, 2], a[:, 0]
    d[:, 2, 0], d[:, 2, 1] = a[:, 1], -a[:, 0]
    return p_s, d


def observation_cameras(cam_from_world: np.ndarray, frame: np.ndarray, rows: np.ndarray, shutter: RollingShutter
                        ) -> np.ndarray:
    """[O x 4 x 4] cam_from_world of each observation at its row's time: exp(s xi_f)^-1 applied to its frame's
    camera [N x 4 x 4] (frame [O], image rows [O]; the shutter's velocities, row spans and readout)."""
    s = shutter.readout_s * row_phase(rows, shutter.row_span[frame])
    xi = s[:, None] * shutter.velocity[frame]
    step = np.tile(np.eye(4), (len(frame), 1, 1))  # cam(t_f) from cam(t_f + s)
    step[:, :3, :3] = Rotation.from_rotvec(xi[:, :3]).as_matrix()
    step[:, :3, 3] = xi[:, 3:]
    return invert_rigid(step) @ cam_from_world[frame]
