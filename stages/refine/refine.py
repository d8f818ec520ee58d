"""The refine stage for one sequence: bundle adjustment over feature tracks, kept only when it helps.

Tracks come from the inlier matches of the final (GART) registrations. A share of whole tracks is held
aside; the bundle adjustment never sees them, and the refined poses are kept only when they lower the
held-aside error (depth-lifted points reprojected into the other frames of their track) by at least
``min_gain``. Frames the synchronization did not register keep their interpolated poses, re-interpolated
between the refined neighbours.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from stages.common.feature_store import FeatureStore
from stages.common.poses import interpolate_missing

from .bundle import BundleConfig, bundle_adjust
from .holdout import holdout_error, holdout_triangulation_error, split_holdout
from .tracks import build_tracks

log = logging.getLogger("syncpose.refine")


@dataclass
class RefineConfig:
    """method: ``bundle`` or ``none``; holdout_fraction of the tracks scores the result; min_gain: the
    relative drop of the held-aside error needed to keep the refined poses; check: ``pixels`` (held
    tracks triangulated from their pixels only: independent of the depth's errors), ``depth`` (held
    observations lifted with their depth and reprojected) or ``both`` (both must drop).

    Defaults chosen on the misregistered-depth synthetic family and the real TUM sample together (see
    the README): windows of 200 frames (40-frame windows held too many frames fixed and lost accuracy on
    both), a Cauchy loss, and the two-sided check, which rejects the refinement on the synthetic family
    (where it hurt) and keeps it on the real sample (where it helped)."""

    method: str = "bundle"
    bundle: BundleConfig = field(default_factory=lambda: BundleConfig(window=200, overlap=50, loss="cauchy"))
    holdout_fraction: float = 0.15
    min_gain: float = 0.02
    check: str = "both"
    max_step_change_m: float = 0.05  # between consecutive registered frames: the refinement may change the
    max_step_change_ratio: float = 0.5  # relative translation by at most this (+ this share of the step)
    max_step_change_deg: float = 5.0  # and the relative rotation by at most this
    seed: int = 0

    def __post_init__(self) -> None:
        if self.method not in ("bundle", "none"):
            raise ValueError(f"refine method must be 'bundle' or 'none', got {self.method!r}")
        if self.check not in ("pixels", "depth", "both"):
            raise ValueError(f"refine check must be 'pixels', 'depth' or 'both', got {self.check!r}")


@dataclass
class RefineOutcome:
    world_from_cam: np.ndarray
    kept: str  # "bundle" or "none"
    gain: float | None  # held-aside error before / after (None when not measured)
    before: float | None
    after: float | None


def largest_step_change(before: np.ndarray, after: np.ndarray, registered: np.ndarray, config: RefineConfig
                        ) -> str | None:
    """Why ``after`` [N x 4 x 4] is not a small correction of ``before`` (world_from_cam) between consecutive
    registered frames, or None when it is. A frame the bundle adjustment constrains weakly can be thrown
    far away (its few residuals all land in the robust loss's flat tail) while the held-aside tracks,
    scored by their median, barely notice; correcting depth bias or drift changes each step by little."""
    idx = np.flatnonzero(registered)
    for a, b in zip(idx[:-1], idx[1:]):
        step_before = np.linalg.inv(before[a]) @ before[b]
        step_after = np.linalg.inv(after[a]) @ after[b]
        moved = float(np.linalg.norm(step_after[:3, 3] - step_before[:3, 3]))
        limit = config.max_step_change_m + config.max_step_change_ratio * float(np.linalg.norm(step_before[:3, 3]))
        cos = (np.trace(step_before[:3, :3].T @ step_after[:3, :3]) - 1.0) / 2.0
        turned = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
        if moved > limit or turned > config.max_step_change_deg:
            return f"the step from frame {a} to {b} by {moved:.3f} m / {turned:.1f} deg"
    return None


def refine_sequence(store: FeatureStore, timestamps: np.ndarray, intrinsics: np.ndarray, world_from_cam: np.ndarray,
                    registered: np.ndarray, pair_frames: np.ndarray, pair_matches: list[np.ndarray],
                    config: RefineConfig) -> RefineOutcome:
    """world_from_cam [N x 4 x 4] synchronized poses, registered [N] bool, intrinsics [N x 4],
    pair_frames [P x 2] with pair_matches[p] [M_p x 2] inlier keypoint indices -> RefineOutcome"""
    if config.method == "none" or registered.sum() < 2 or len(pair_frames) == 0:
        return RefineOutcome(world_from_cam, "none", None, None, None)
    tracks = build_tracks(pair_frames, pair_matches)
    if tracks.num_tracks < 10:
        return RefineOutcome(world_from_cam, "none", None, None, None)
    train, held = split_holdout(tracks, config.holdout_fraction, config.seed)

    def pixels(frame: np.ndarray, keypoint: np.ndarray) -> np.ndarray:
        return np.asarray(store.keypoints[store.offsets[frame] + keypoint], dtype=np.float64)

    def depths(frame: np.ndarray, keypoint: np.ndarray) -> np.ndarray:
        return np.asarray(store.points[store.offsets[frame] + keypoint, 2], dtype=np.float64)

    def score(poses: np.ndarray) -> np.ndarray:
        """[pixel-only error, depth-lifted error] on the held-aside tracks (px); the unused one is NaN."""
        return np.array([
            holdout_triangulation_error(poses, intrinsics, held, pixels) if config.check != "depth" else np.nan,
            holdout_error(poses, intrinsics, held, pixels, depths) if config.check != "pixels" else np.nan])

    fixed = ~registered
    fixed[int(np.flatnonzero(registered)[0])] = True  # the first registered frame holds the gauge
    before = score(world_from_cam)
    result = bundle_adjust(world_from_cam, intrinsics, train, pixels, depths, fixed=fixed, config=config.bundle)
    refined = result.world_from_cam
    if not np.isfinite(refined[registered]).all():
        log.warning("bundle adjustment produced non-finite poses; kept the synchronized ones")
        return RefineOutcome(world_from_cam, "none", None, before, None)
    refined = interpolate_missing(refined, timestamps, registered)
    jump = largest_step_change(world_from_cam, refined, registered, config)
    if jump is not None:
        log.warning("bundle adjustment moved %s; kept the synchronized poses", jump)
        return RefineOutcome(world_from_cam, "none", None, None, None)
    after = score(refined)
    used = ~np.isnan(before) | ~np.isnan(after)
    keep = bool(used.any()) and bool(np.all(after[used] < before[used] * (1.0 - config.min_gain)))
    first = int(np.flatnonzero(used)[0]) if used.any() else 0
    gain = float(before[first] / after[first]) if used.any() and after[first] > 0 else None
    log.info("bundle adjustment: held-aside error (pixels, depth) %s -> %s px (%s), %d tracks, %.1f s",
             np.round(before, 3), np.round(after, 3), "kept" if keep else "not kept", result.num_tracks, result.seconds)
    return RefineOutcome(refined if keep else world_from_cam, "bundle" if keep else "none", gain,
                         float(before[first]), float(after[first]))
