"""Dense odometry factors moved from the depth camera's times to the colour camera's.

The dense odometry aligns depth images, so it measures where the *depth* camera was: at the depth image's
time, ``dt_f + tau`` after the colour image of frame f (dt_f: the difference of the two timestamps, which
the frames manifest knows; tau: a constant offset that the files do not show, e.g. a sensor that stamps its
depth files with the colour time). The bundle adjustment's poses are the colour camera's. With
E_f = exp((dt_f + tau) xi_f), xi_f the body velocity (:func:`stages.refine.joint.depth_trajectory`, with the
colour and depth cameras otherwise registered), a measured depth_b_from_depth_a = M becomes

    cam_b_from_cam_a = E_b M E_a^-1.

Under a steady motion E_b and E_a cancel and nothing changes; under a jerky one (hand shake, quick turns) a
10 ms offset moves the relative pose of neighbouring frames by tenths of a degree, far more than the
odometry's own noise (measured on the real-like families: 0.82 -> 0.31 deg against ground truth).

tau is estimated per sequence by a grid search: the offset whose aligned factors agree best (median rotation
residual) with the starting poses, kept only when that agreement is better than at tau = 0 by
``time_offset_min_gain``. The velocities come from the starting poses (the synchronized ones).

Measured (docs/refinement.md): the search finds 12 ms on real_fast_motion (truth 10), 18 ms on
time_offset_depth_scale (25), 6 ms on real_easy (10), 0 on the other families and -12 ms on the TUM sample
(the joint refinement's estimate: -8 to -13 ms). Moving the factors (``time_align``) helped real_easy a little
(SE(3) ATE 0.258 -> 0.254 cm) but raised the TUM sample's 1.685 -> 1.854 cm, so it is off by default; the
estimate still says whether the odometry saw the colour camera's own instants (:mod:`stages.refine.shared_error`).

Shapes: N frames, E factors.
"""

from __future__ import annotations

import logging

import numpy as np

from .config import OdometryConfig
from .joint import Calibration, depth_trajectory
from .pose_factors import PoseFactors, left_errors

log = logging.getLogger("syncpose.refine")


def colour_from_depth_motion(world_from_cam: np.ndarray, timestamps: np.ndarray, depth_timestamps: np.ndarray,
                             time_offset_s: float) -> np.ndarray:
    """[N x 4 x 4] E_f: the colour camera's pose at its time from the depth camera's at the depth time.

    world_from_cam: [N x 4 x 4] colour poses; timestamps, depth_timestamps: [N] s."""
    depth_cams = depth_trajectory(world_from_cam, timestamps, depth_timestamps, Calibration(time_offset_s=time_offset_s))
    return np.linalg.inv(world_from_cam) @ depth_cams


def aligned(factors: PoseFactors, motion: np.ndarray) -> PoseFactors:
    """``factors`` with each measurement M (a, b) replaced by E_b M E_a^-1 (module docstring); motion: [N x 4 x 4]."""
    moved = motion[factors.b] @ factors.cam_b_from_cam_a @ np.linalg.inv(motion[factors.a])
    return PoseFactors(factors.a, factors.b, moved, factors.information, factors.noise_m, factors.group, factors.far)


def rotation_disagreement(factors: PoseFactors, world_from_cam: np.ndarray) -> float:
    """Median rotation (rad) between the factors' measurements and the relative poses of ``world_from_cam``."""
    cam_from_world = np.linalg.inv(world_from_cam)
    errors = left_errors(cam_from_world[factors.a], cam_from_world[factors.b], factors.cam_b_from_cam_a)
    return float(np.median(np.linalg.norm(errors[:, :3], axis=1)))


def estimate_time_offset(factors: PoseFactors, world_from_cam: np.ndarray, timestamps: np.ndarray,
                         depth_timestamps: np.ndarray | None, config: OdometryConfig) -> float:
    """tau in s: the depth images' offset beyond their timestamps that the factors show (module docstring), 0
    when none lowers the disagreement with ``world_from_cam`` [N x 4 x 4] (the starting poses) by
    ``time_offset_min_gain``. timestamps, depth_timestamps: [N] s (None: the same)."""
    if not len(factors) or config.max_time_offset_s <= 0:
        return 0.0
    timestamps = np.asarray(timestamps, dtype=np.float64)
    depth_timestamps = timestamps if depth_timestamps is None else np.asarray(depth_timestamps, dtype=np.float64)

    def score(tau: float) -> float:
        return rotation_disagreement(aligned(factors, colour_from_depth_motion(world_from_cam, timestamps,
                                                                               depth_timestamps, tau)), world_from_cam)

    step = config.time_offset_step_s
    grid = np.arange(-config.max_time_offset_s, config.max_time_offset_s + step / 2, step)
    costs = np.array([score(float(t)) for t in grid])
    at_zero = score(0.0)
    best = int(np.argmin(costs))
    tau = float(grid[best]) if costs[best] <= (1.0 - config.time_offset_min_gain) * at_zero else 0.0
    log.info("dense odometry timing: depth %.1f ms after colour beyond the timestamps (rotation residual %.3f deg "
             "at 0, %.3f deg at %.1f ms)", tau * 1000, np.degrees(at_zero), np.degrees(costs[best]), grid[best] * 1000)
    return tau


def time_aligned(factors: PoseFactors, world_from_cam: np.ndarray, timestamps: np.ndarray,
                 depth_timestamps: np.ndarray | None, time_offset_s: float) -> PoseFactors:
    """The factors moved to the colour camera's times (module docstring), for depth images taken
    ``depth_timestamps - timestamps + time_offset_s`` after the colour ones; world_from_cam: [N x 4 x 4]."""
    timestamps = np.asarray(timestamps, dtype=np.float64)
    depth_timestamps = timestamps if depth_timestamps is None else np.asarray(depth_timestamps, dtype=np.float64)
    return aligned(factors, colour_from_depth_motion(world_from_cam, timestamps, depth_timestamps, time_offset_s))
