"""The refine stage for one sequence: bundle adjustment over feature tracks, kept only when it helps.

Tracks come from the inlier matches of the final (GART) registrations; dense RGB-D odometry between
neighbouring registered frames adds relative-pose factors (:mod:`stages.refine.odometry`). A share of whole
tracks is held aside; the bundle adjustment never sees them, and the refined poses are kept unless they
raise a held-aside error (depth-lifted points reprojected into the other frames of their track, and the
held-aside tracks triangulated from their pixels alone) by more than ``-min_gain``. Frames the
synchronization did not register keep their interpolated poses, re-interpolated between the refined
neighbours.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

from stages.common.errors import InputError
from stages.common.feature_store import FeatureStore
from stages.common.poses import interpolate_missing
from stages.common.rgbd import Camera, load_depth
from stages.evaluate.metrics import rotation_angle

from .bundle import BundleResult, ReadoutNotSeen, ReadoutProbe, bundle_adjust
from .config import RefineConfig  # defined there (no scipy); re-exported
from .consistency import pair_residuals
from .factor_timing import estimate_time_offset, time_aligned
from .holdout import holdout_error, holdout_triangulation_error, split_holdout
from .joint import Calibration, JointConfig, dense_frame, depth_trajectory, joint_adjust, undistort_depth
from .odometry import dense_odometry
from .pose_factors import PoseFactors
from .rolling_shutter import RollingShutter, body_velocity
from .shared_error import shared_keypoint_error
from .tracks import Tracks, build_tracks

log = logging.getLogger("syncpose.refine")


@dataclass
class RefineOutcome:
    world_from_cam: np.ndarray
    kept: str  # "joint", "bundle" or "none"
    gain: float | None  # held-aside error before / after (None when not measured)
    before: float | None
    after: float | None
    reason: str | None = None  # why the kept candidate won (or why the dense joint one did not)
    calibration: Calibration | None = None  # the joint refinement's estimate (also when not kept)
    joint_world_from_cam: np.ndarray | None = None  # [N x 4 x 4] the joint candidate (also when not kept)
    readout_s: float | None = None  # the rolling shutter's readout in the kept trajectory's camera model
    readout_estimate_s: float | None = None  # the bundle adjustment's readout where it mattered, kept or not


def _step_change(step_before: np.ndarray, step_after: np.ndarray) -> tuple[float, float]:
    """(metres, degrees) between two relative poses [4 x 4]."""
    moved = float(np.linalg.norm(step_after[:3, 3] - step_before[:3, 3]))
    return moved, float(np.degrees(rotation_angle((step_before[:3, :3].T @ step_after[:3, :3])[None])[0]))


def odometry_steps(factors: PoseFactors | None) -> dict[tuple[int, int], list[np.ndarray]]:
    """The dense odometry's estimates of cam_a_from_cam_b [4 x 4] per frame pair (a < b) of ``factors``, those
    refused as factors for moving the synchronized step too far (``factors.far``) included."""
    steps: dict[tuple[int, int], list[np.ndarray]] = {}
    if factors is None:
        return steps
    for a, b, m in [*zip(factors.a, factors.b, factors.cam_b_from_cam_a), *factors.far]:
        a, b = int(a), int(b)
        if a < b:
            steps.setdefault((a, b), []).append(np.linalg.inv(m))
        else:
            steps.setdefault((b, a), []).append(m)
    return steps


def largest_step_change(before: np.ndarray, after: np.ndarray, registered: np.ndarray, config: RefineConfig,
                        witness: dict[tuple[int, int], list[np.ndarray]] | None = None) -> str | None:
    """Why ``after`` [N x 4 x 4] is not a small correction of ``before`` (world_from_cam) between consecutive
    registered frames, or None when it is. A frame the bundle adjustment constrains weakly can be thrown
    far away (its few residuals all land in the robust loss's flat tail) while the held-aside tracks,
    scored by their median, barely notice; correcting depth bias or drift changes each step by little.

    witness: the dense odometry's estimates of steps (:func:`odometry_steps`); a larger change of a step is
    a correction where every estimate of that step lies within the bounds of the new step and nearer to it
    than to the old one (with ``config.step_witness``). A thrown frame is where no odometry puts it."""
    idx = np.flatnonzero(registered)
    witnessed = 0
    for a, b in zip(idx[:-1], idx[1:]):
        step_before = np.linalg.inv(before[a]) @ before[b]
        step_after = np.linalg.inv(after[a]) @ after[b]
        moved, turned = _step_change(step_before, step_after)
        limit = config.max_step_change_m + config.max_step_change_ratio * float(np.linalg.norm(step_before[:3, 3]))
        if moved <= limit and turned <= config.max_step_change_deg:
            continue
        seen = (witness or {}).get((int(a), int(b)), []) if config.step_witness else []
        if seen and all(_witnesses(m, step_before, step_after, limit, config.max_step_change_deg) for m in seen):
            witnessed += 1
            continue
        return f"the step from frame {a} to {b} by {moved:.3f} m / {turned:.1f} deg"
    if witnessed:
        log.info("%d larger step changes witnessed by the dense odometry", witnessed)
    return None


def _witnesses(measured: np.ndarray, step_before: np.ndarray, step_after: np.ndarray, limit_m: float,
               limit_deg: float) -> bool:
    """Whether an odometry estimate [4 x 4] of a step lies within the bounds of the new step and nearer to it
    than to the old one."""
    to_after, turned_after = _step_change(measured, step_after)
    to_before, _ = _step_change(measured, step_before)
    return to_after <= limit_m and turned_after <= limit_deg and to_after < to_before


def refine_sequence(store: FeatureStore, timestamps: np.ndarray, intrinsics: np.ndarray, world_from_cam: np.ndarray,
                    registered: np.ndarray, pair_frames: np.ndarray, pair_matches: list[np.ndarray],
                    config: RefineConfig, frames: list[dict[str, Any]] | None = None) -> RefineOutcome:
    """world_from_cam [N x 4 x 4] synchronized poses, registered [N] bool, intrinsics [N x 4],
    pair_frames [P x 2] with pair_matches[p] [M_p x 2] inlier keypoint indices -> RefineOutcome.

    frames: the rows of the frames manifest (depth maps, depth timestamps); with them and
    ``config.joint_enabled`` the dense joint refinement is tried as a third candidate."""
    if config.method == "none" or registered.sum() < 2 or len(pair_frames) == 0:
        return RefineOutcome(world_from_cam, "none", None, None, None, "nothing to refine")
    tracks = build_tracks(pair_frames, pair_matches)
    if tracks.num_tracks < 10:
        return RefineOutcome(world_from_cam, "none", None, None, None, "fewer than 10 tracks")
    train, held = split_holdout(tracks, config.holdout_fraction, config.seed)

    def pixels(frame: np.ndarray, keypoint: np.ndarray) -> np.ndarray:
        return np.asarray(store.keypoints[store.offsets[frame] + keypoint], dtype=np.float64)

    def depths(frame: np.ndarray, keypoint: np.ndarray) -> np.ndarray:
        return np.asarray(store.points[store.offsets[frame] + keypoint, 2], dtype=np.float64)

    def score(poses: np.ndarray, readout_s: float | None = None) -> np.ndarray:
        """[pixel-only error, depth-lifted error] on the held-aside tracks (px); the unused one is NaN. With a
        readout, each pixel is seen from its row's camera (the poses' own velocities)."""
        seen = None
        if readout_s is not None and shutter is not None:
            seen = dataclasses.replace(shutter, velocity=body_velocity(poses, timestamps), readout_s=readout_s)
        return np.array([
            holdout_triangulation_error(poses, intrinsics, held, pixels, shutter=seen) if config.check != "depth"
            else np.nan,
            holdout_error(poses, intrinsics, held, pixels, depths, shutter=seen) if config.check != "pixels"
            else np.nan])

    fixed = ~registered
    fixed[int(np.flatnonzero(registered)[0])] = True  # the first registered frame holds the gauge
    shutter = rolling_shutter(world_from_cam, timestamps, intrinsics, frames, config)
    factors, tau = None, 0.0
    if frames is not None and config.odometry_enabled:
        factors = dense_odometry(frames, world_from_cam, registered, config.odometry)
        depth_ts = _depth_timestamps(frames)
        tau = estimate_time_offset(factors, world_from_cam, timestamps, depth_ts, config.odometry)
        if config.odometry.time_align:
            factors = time_aligned(factors, world_from_cam, timestamps, depth_ts, tau)
    witness = odometry_steps(factors)
    sparse, filtered = _sparse_candidate(world_from_cam, timestamps, intrinsics, registered, train, pixels, depths,
                                         score, fixed, config, factors, shutter, witness)
    if config.filtered_tracks_everywhere:  # the other candidates without the observations the filter left out
        train = filtered
    if factors is not None and len(factors) and config.shared_error_ratio > 0:
        modelled = shutter if sparse.readout_s is not None else None  # the shutter where the bundle modelled it
        sparse = _shared_error_candidate(sparse, world_from_cam, timestamps, depth_ts, intrinsics, registered, train,
                                         pixels, depths, fixed, frames, factors, tau, config, modelled, witness)
    if frames is None or not config.joint_enabled:
        return sparse
    held_shutter = None
    if shutter is not None and sparse.readout_estimate_s is not None:
        held_shutter = dataclasses.replace(shutter, velocity=body_velocity(sparse.world_from_cam, timestamps),
                                           readout_s=sparse.readout_estimate_s, estimate=False)
    return _joint_candidate(sparse, world_from_cam, timestamps, intrinsics, registered, train, pixels, depths, score,
                            fixed, pair_frames, frames, config, held_shutter, witness)


def rolling_shutter(world_from_cam: np.ndarray, timestamps: np.ndarray, intrinsics: np.ndarray,
                    frames: list[dict[str, Any]] | None, config: RefineConfig) -> RollingShutter | None:
    """The colour camera's rolling shutter for the bundle adjustment (None when ``config`` turns it off): the
    frames' body velocities from the synchronized poses [N x 4 x 4] at ``timestamps`` [N], and their image
    heights (from ``frames``, else 2 cy + 1 from ``intrinsics`` [N x 4])."""
    if not config.rolling_shutter or len(world_from_cam) < 2 or config.bundle.solver != "lm":
        return None  # (the scipy cross-check solver has no readout unknown)
    if frames is not None and all(r.get("height") for r in frames):
        span = np.array([float(r["height"]) - 1.0 for r in frames])
    else:
        span = 2.0 * np.asarray(intrinsics, dtype=np.float64)[:, 3]
    velocity = body_velocity(np.asarray(world_from_cam, dtype=np.float64), np.asarray(timestamps, dtype=np.float64))
    velocity = np.where(np.isfinite(velocity), velocity, 0.0)
    return RollingShutter(velocity, np.maximum(span, 1.0), 0.0, True, config.max_readout_s,
                          np.asarray(timestamps, dtype=np.float64))


def _sparse_candidate(world_from_cam, timestamps, intrinsics, registered, train, pixels, depths, score, fixed,
                      config: RefineConfig, factors=None, shutter=None, witness=None
                      ) -> tuple[RefineOutcome, Tracks]:  # noqa: ANN001
    """The sparse bundle adjustment (with the odometry ``factors`` when given), kept over the synchronized poses
    unless a held-aside error rises by more than ``-min_gain``; and the tracks of ``train`` it kept (those left
    after the observation filter)."""
    before = score(world_from_cam)
    focal = float(np.median(intrinsics[:, 0]))
    probe = ReadoutProbe(config.readout_probe_iterations, 0.5 * config.min_readout_shift_px, focal)
    try:
        result = bundle_adjust(world_from_cam, intrinsics, train, pixels, depths, fixed=fixed, config=config.bundle,
                               pose_factors=factors, shutter=shutter, probe=probe)
    except ReadoutNotSeen as seen:  # the probe saw no shutter
        log.info("rolling shutter: %s at the median angular speed; not modelled", seen)
        result = None
    if result is not None and result.readout_s is not None:
        shift = shutter.with_readout(result.readout_s).shift_px(focal)
        if shift < config.min_readout_shift_px:
            log.info("rolling shutter: readout %.1f ms moves the rows by %.2f px at the median angular speed; "
                     "not modelled", 1000 * result.readout_s, shift)
            result = None
        else:
            log.info("rolling shutter: readout %.1f ms (rows moved by %.2f px at the median angular speed)",
                     1000 * result.readout_s, shift)
    if result is None:  # a shutter too small to matter: the plain bundle adjustment, as before
        result = bundle_adjust(world_from_cam, intrinsics, train, pixels, depths, fixed=fixed, config=config.bundle,
                               pose_factors=factors)
    filtered = train
    if config.outlier_px > 0:
        result, filtered = _without_outliers(result, intrinsics, train, pixels, depths, fixed, config, factors, shutter)
    refined = result.world_from_cam
    if not np.isfinite(refined[registered]).all():
        log.warning("bundle adjustment produced non-finite poses; kept the synchronized ones")
        return RefineOutcome(world_from_cam, "none", None, before, None, "bundle adjustment not finite"), filtered
    refined = interpolate_missing(refined, timestamps, registered)
    jump = largest_step_change(world_from_cam, refined, registered, config, witness)
    if jump is not None:
        log.warning("bundle adjustment moved %s; kept the synchronized poses", jump)
        return RefineOutcome(world_from_cam, "none", None, None, None, f"bundle adjustment moved {jump}",
                             readout_estimate_s=result.readout_s), filtered
    after = score(refined, result.readout_s)  # each trajectory scored with its own model of the camera
    used = ~np.isnan(before) | ~np.isnan(after)
    keep = bool(used.any()) and bool(np.all(after[used] < before[used] * (1.0 - config.min_gain)))
    first = int(np.flatnonzero(used)[0]) if used.any() else 0
    gain = float(before[first] / after[first]) if used.any() and after[first] > 0 else None
    if gain is not None and not np.isfinite(gain):  # a degenerate score (e.g. a camera that never moved)
        gain = None
    odometry = ""
    if factors is not None:
        noise = "" if factors.noise_m is None else f" (noise {factors.noise_m * 1000:.2f} mm from their closure)"
        odometry = f" with {len(factors)} dense odometry factors{noise}"
    log.info("bundle adjustment%s: held-aside error (pixels, depth) %s -> %s px (%s), %d tracks, %.1f s", odometry,
             np.round(before, 3), np.round(after, 3), "kept" if keep else "not kept", result.num_tracks, result.seconds)
    why = (f"held-aside error (pixels, depth) {np.round(before, 3).tolist()} -> {np.round(after, 3).tolist()} px: "
           f"bundle{odometry} {'kept' if keep else 'not kept'}")
    if result.readout_s is not None:
        why += f" (rolling-shutter readout {1000 * result.readout_s:.1f} ms)"
    return RefineOutcome(refined if keep else world_from_cam, "bundle" if keep else "none", gain,
                         float(before[first]), float(after[first]), why, readout_s=result.readout_s if keep else None,
                         readout_estimate_s=result.readout_s), filtered


def _without_outliers(result: BundleResult, intrinsics: np.ndarray, train: Tracks, pixels, depths, fixed,  # noqa: ANN001
                      config: RefineConfig, factors=None, shutter=None) -> tuple[BundleResult, Tracks]:  # noqa: ANN001
    """The bundle adjustment again, from ``result``'s poses, without the observations of ``train`` that it left
    farther from their points than ``config.outlier_px`` and ``config.outlier_median_ratio`` times the median
    (tracks left with one observation go too); ``result`` itself where there are none. The readout it estimated
    (if any) is held. Also returns the tracks it adjusted (``train`` where none were left out)."""
    error = result.pixel_error_px
    used = np.zeros(len(train), bool) if error is None else np.isfinite(error)
    if not used.any():
        return result, train
    threshold = max(config.outlier_px, config.outlier_median_ratio * float(np.median(error[used])))
    bad = used & (error > threshold)
    if not bad.any():
        return result, train
    kept = Tracks(train.frame[~bad], train.keypoint[~bad], train.track[~bad], train.num_tracks)
    kept = kept.select(kept.lengths() >= 2)
    seen = None
    if shutter is not None and result.readout_s is not None:
        seen = dataclasses.replace(shutter.with_readout(result.readout_s), estimate=False)
    bundle = config.bundle
    if config.outlier_iterations > 0:  # it starts near its optimum
        bundle = dataclasses.replace(bundle, max_iterations=config.outlier_iterations)
    again = bundle_adjust(result.world_from_cam, intrinsics, kept, pixels, depths, fixed=fixed, config=bundle,
                          pose_factors=factors, shutter=seen)
    log.info("bundle adjustment: %d of %d observations more than %.2f px from their points left out (%d of %d "
             "tracks kept), adjusted again in %.1f s", int(bad.sum()), int(used.sum()),
             threshold, kept.num_tracks, train.num_tracks, again.seconds)
    return dataclasses.replace(again, readout_s=result.readout_s, seconds=result.seconds + again.seconds), kept


def _depth_timestamps(frames: list[dict[str, Any]]) -> np.ndarray:
    return np.array([float(r.get("depth_timestamp", r["timestamp"])) for r in frames])


def _shared_error_candidate(kept: RefineOutcome, world_from_cam, timestamps, depth_ts, intrinsics, registered, train,
                            pixels, depths, fixed, frames, factors, tau: float, config: RefineConfig,
                            shutter: RollingShutter | None = None, witness=None) -> RefineOutcome:  # noqa: ANN001
    """The bundle adjustment with the keypoints' shared per-frame error, when the odometry finds one
    (:mod:`stages.refine.shared_error`); it replaces the kept candidate when it passes the step guard and lowers
    the dense depth residual consistently over frame pairs (the held-aside keypoints share the error it models,
    so they cannot judge it). depth_ts: [N] the frames' depth timestamps."""
    apart = float(np.max(np.abs(depth_ts - timestamps))) + abs(tau)
    if apart > config.shared_error_max_apart_s:
        log.info("keypoints' shared error: not tested (depth up to %.1f ms apart from colour)", apart * 1000)
        return kept
    shared_px, why = shared_keypoint_error(factors, kept.world_from_cam, float(np.median(intrinsics[:, 0])),
                                           config.shared_error_ratio, config.odometry.min_triangles)
    if shared_px is None:
        log.info("keypoints' shared error: none (%s)", why)
        return kept
    bundle = dataclasses.replace(config.bundle, frame_sigma_px=shared_px)
    result = bundle_adjust(world_from_cam, intrinsics, train, pixels, depths, fixed=fixed, config=bundle,
                           pose_factors=factors, shutter=shutter)
    refined = result.world_from_cam
    if not np.isfinite(refined[registered]).all():
        return dataclasses.replace(kept, reason=f"{kept.reason}; shared-error bundle not finite")
    refined = interpolate_missing(refined, timestamps, registered)
    jump = largest_step_change(world_from_cam, refined, registered, config, witness)
    if jump is not None:
        log.warning("bundle adjustment with the shared error moved %s; not kept", jump)
        return dataclasses.replace(kept, reason=f"{kept.reason}; shared-error bundle moved {jump}")
    calib = Calibration(time_offset_s=tau)
    new_res, kept_res = pair_residuals(frames, [depth_trajectory(refined, timestamps, depth_ts, calib),
                                                depth_trajectory(kept.world_from_cam, timestamps, depth_ts, calib)])
    better, test = lower_residual(new_res, kept_res, 0.0, config.joint_min_t)
    verdict = "kept" if better else "not kept"
    log.info("keypoints' shared error %.2f px (%s): bundle adjustment with it vs %s: %s: %s", shared_px, why,
             kept.kept, test, verdict)
    reason = f"keypoints' shared error {shared_px:.2f} px ({why}), bundle with it {verdict}: {test}"
    if not better:
        return dataclasses.replace(kept, reason=f"{kept.reason}; {reason}")
    return RefineOutcome(refined, "bundle", None, kept.before, None, f"{kept.reason}; {reason}",
                         readout_s=result.readout_s, readout_estimate_s=result.readout_s)


def lower_residual(new: np.ndarray, old: np.ndarray, min_gain: float, min_t: float) -> tuple[bool, str]:
    """Whether the per-pair residuals ``new`` [P] are lower than ``old`` [P] by ``min_gain`` on average,
    consistently over the pairs (paired t <= -``min_t``), and the figures that say so."""
    if new.size == 0:
        return False, "no frame pairs overlap for the depth residual"
    diff = new - old
    spread = diff.std(ddof=1) / np.sqrt(diff.size) if diff.size > 1 else 0.0
    t = float(diff.mean() / spread) if spread > 0 else 0.0
    better = bool(new.mean() <= (1.0 - min_gain) * old.mean() and t <= -min_t)
    return better, f"depth residual {old.mean():.4f} -> {new.mean():.4f} (t {t:+.1f})"


def choose_joint(pixel_kept: float, pixel_joint: float, joint_residuals: np.ndarray, kept_residuals: np.ndarray,
                 config: RefineConfig) -> tuple[bool, str]:
    """Whether the joint candidate replaces the kept one, and why (ground-truth free).

    pixel_*: the depth-free held-aside error (px; NaN = not measured); *_residuals: [P] per-frame-pair dense
    depth residuals of the two trajectories on the same pairs (empty = not computed). The joint candidate must
    not raise the depth-free error by more than ``joint_pixel_tolerance`` (the depth maps cannot vouch for
    themselves: that check does not read them) and must lower the depth residual by ``joint_min_gain``,
    consistently over the pairs (paired t <= -``joint_min_t``)."""
    if np.isfinite(pixel_kept) and not pixel_joint <= (1.0 + config.joint_pixel_tolerance) * pixel_kept:
        return False, f"depth-free held-aside error {pixel_kept:.3f} -> {pixel_joint:.3f} px"
    better, test = lower_residual(joint_residuals, kept_residuals, config.joint_min_gain, config.joint_min_t)
    if joint_residuals.size == 0:
        return False, test
    return better, f"depth-free held-aside error {pixel_kept:.3f} -> {pixel_joint:.3f} px, {test}"


def _dense_frames(frames: list[dict[str, Any]], config: JointConfig):  # noqa: ANN202
    """frame index -> DenseFrame (None where the depth map cannot be read: that frame gets no dense terms)."""

    def load(f: int):  # noqa: ANN202
        camera = Camera.from_row(frames[f])
        try:
            depth = load_depth(frames[f])
        except InputError as exc:
            log.warning("joint refinement: %s; frame %d gets no dense terms", exc, f)
            return None
        return dense_frame(depth, camera.intrinsics(), config, undistort_depth(camera))  # maps cached per camera
    return load


def _joint_candidate(kept: RefineOutcome, world_from_cam, timestamps, intrinsics, registered, train, pixels, depths,
                     score, fixed, pair_frames, frames, config: RefineConfig,
                     shutter: RollingShutter | None = None, witness=None) -> RefineOutcome:  # noqa: ANN001
    """The dense joint refinement against the candidate kept so far (synchronized or sparse); ``shutter``: the
    rolling shutter with the bundle adjustment's readout, held."""
    depth_ts = _depth_timestamps(frames)
    edges = np.asarray(pair_frames, dtype=np.int64).reshape(-1, 2)
    edges = edges[registered[edges[:, 0]] & registered[edges[:, 1]]]
    joint = dataclasses.replace(config.joint, bundle=config.bundle)  # the same windows, noise and loss as the bundle
    result = joint_adjust(kept.world_from_cam, intrinsics, train, pixels, depths, _dense_frames(frames, joint),
                          edges, timestamps, depth_ts, fixed=fixed, config=joint, shutter=shutter)
    calib = result.calibration
    refined = result.world_from_cam
    if not np.isfinite(refined[registered]).all():
        return dataclasses.replace(kept, reason=f"{kept.reason}; joint not finite", calibration=calib)
    refined = interpolate_missing(refined, timestamps, registered)
    kept = dataclasses.replace(kept, joint_world_from_cam=refined)
    jump = largest_step_change(world_from_cam, refined, registered, config, witness)
    if jump is not None:
        log.warning("joint refinement moved %s; not kept", jump)
        return dataclasses.replace(kept, reason=f"{kept.reason}; joint moved {jump}", calibration=calib)
    joint_readout = None if shutter is None else shutter.readout_s  # the joint's camera model
    pixel_kept, pixel_joint = score(kept.world_from_cam, kept.readout_s)[0], score(refined, joint_readout)[0]
    joint_res = kept_res = np.zeros(0)
    if not np.isfinite(pixel_kept) or pixel_joint <= (1.0 + config.joint_pixel_tolerance) * pixel_kept:
        # each trajectory scored with its own model of where the depth camera was (only when it can matter)
        joint_res, kept_res = pair_residuals(frames, [depth_trajectory(refined, timestamps, depth_ts, calib),
                                                      depth_trajectory(kept.world_from_cam, timestamps, depth_ts,
                                                                       Calibration())])
    better, why = choose_joint(pixel_kept, pixel_joint, joint_res, kept_res, config)
    log.info("joint refinement vs %s: %s: %s", kept.kept, why, "kept" if better else "not kept")
    if not better:
        return dataclasses.replace(kept, calibration=calib, reason=f"{kept.reason}; joint not kept: {why}")
    gain = float(pixel_kept / pixel_joint) if pixel_joint > 0 else None
    return RefineOutcome(refined, "joint", gain, float(pixel_kept), float(pixel_joint),
                         f"joint kept over {kept.kept}: {why}", calib, refined, joint_readout, kept.readout_estimate_s)
