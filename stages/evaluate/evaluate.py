"""Score one estimated trajectory against a sequence's ground truth, by ETH3D's SLAM benchmark rules.

The rules (DESIGN section 5):
1. Ground truth: the frames whose ``gt_world_from_cam`` is set. Ingest already interpolated it at the
   image timestamps and dropped it where its samples are more than 1/75 s apart.
2. The estimate is interpolated at those timestamps (linear position, slerp rotation), across any gap,
   and its first / last pose is held before / after its ends -- a lost tail is penalised, not skipped.
3. Umeyama alignment of the estimated onto the true camera centres, SE(3) and Sim(3); the ATE is the
   RMSE of the position residuals after alignment, in cm.
4. ``num_estimated`` counts ground-truth frames with an estimated pose within ``match_tolerance_s`` of
   their timestamp (a real pose, not an interpolated one). ``success`` = SE(3) ATE below
   ``success_threshold_cm`` and every ground-truth frame estimated.
5. RPE (alignment-free): over pairs of consecutive frames (frame i and i + 1) that both have ground
   truth, the error of the estimated relative motion; RMSE of its translation (cm) and angle (deg).
6. Rotation error: after one rotation alignment (the chordal L2 mean of R_gt R_est^T projected to
   SO(3)), the mean and median angle between true and estimated camera rotations (deg).
7. Clock check (a diagnostic, not ETH3D's): the constant offset within +-``clock_search_s`` that, added to the
   estimate's timestamps, gives the lowest mean rotation error, and that error. Where the images' and the
   ground truth's clocks differ (the TUM sample: about -12 ms, for every method), this is where the rotation
   error goes; ``time_offset_s`` then applies a known offset, as evo's ``--t_offset`` and TUM's
   ``associate.py --offset`` do (coverage is still judged on the estimate's own timestamps).
8. Trivial reference: the SE(3) ATE of a camera that never moves (RMS distance of the true camera
   centres from their mean, cm). A result whose ATE is not clearly below it
   (``ate_se3 >= trivial_fraction * trivial_ate``) is marked ``trivial``: on a sequence where the camera
   mostly rotates, a useless estimate can pass the 10 cm rule.
"""

from __future__ import annotations

import logging
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from manifests import column_to_matrices
from stages.common import Trajectory, interpolate_trajectory, read_tum_trajectory

from .alignment import DEGENERATE_VARIANCE
from .metrics import absolute_trajectory_error, relative_pose_errors, rotation_errors, trivial_ate

logger = logging.getLogger("syncpose.evaluate")

M_TO_CM = 100.0


@dataclass(frozen=True)
class EvaluateConfig:
    """success_threshold_cm: SE(3) ATE below this (and full coverage) is a success (ETH3D shows larger
    errors as "fail"); match_tolerance_s: how close an estimated pose's timestamp must be to a frame's
    for the frame to count as estimated; trivial_fraction: a result whose SE(3) ATE is at least this
    fraction of the trivial reference is marked trivial; time_offset_s: added to the estimate's timestamps
    before it is compared with the ground truth (rule 7); clock_search_s / clock_step_s: the range and step
    of the clock check (0: no check)."""

    success_threshold_cm: float = 10.0
    match_tolerance_s: float = 1e-3
    trivial_fraction: float = 0.5
    time_offset_s: float = 0.0
    clock_search_s: float = 0.05
    clock_step_s: float = 0.001

    def __post_init__(self) -> None:
        if not (np.isfinite(self.time_offset_s) and abs(self.time_offset_s) < 10.0):
            raise ValueError(f"evaluate.time_offset_s must be a finite offset under 10 s, got {self.time_offset_s}")
        if not (0.0 <= self.clock_search_s <= 1.0 and self.clock_step_s > 0):
            raise ValueError("evaluate.clock_search_s must be in [0, 1] s and evaluate.clock_step_s > 0, got "
                             f"{self.clock_search_s} and {self.clock_step_s}")

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


def trajectory_from_poses(poses: pa.Table) -> Trajectory:
    """A POSES table of one sequence, method and pass -> Trajectory sorted by timestamp.

    Raises:
        ValueError: several sequences / methods / passes, or two poses with the same timestamp.
    """
    for column in ("sequence", "method", "pass"):
        values = poses.column(column).unique().to_pylist()
        if len(values) > 1:
            raise ValueError(f"poses table mixes several {column} values {sorted(map(str, values))}; pass one")
    ts = np.asarray(poses.column("timestamp").to_numpy(), dtype=np.float64)
    mats, _ = column_to_matrices(poses.column("world_from_cam"))
    order = np.argsort(ts, kind="stable")
    ts, mats = ts[order], mats[order]
    if np.any(np.diff(ts) <= 0):
        k = int(np.flatnonzero(np.diff(ts) <= 0)[0])
        raise ValueError(f"poses table has two poses at timestamp {ts[k]}")
    return Trajectory(ts, mats)


def estimated_mask(estimate_ts: np.ndarray, query_ts: np.ndarray, tolerance_s: float) -> np.ndarray:
    """[M] bool: which of ``query_ts`` [M] have an ``estimate_ts`` [N] (sorted) within ``tolerance_s``."""
    if len(estimate_ts) == 0 or len(query_ts) == 0:
        return np.zeros(len(query_ts), dtype=bool)
    hi = np.searchsorted(estimate_ts, query_ts).clip(0, len(estimate_ts) - 1)
    lo = (hi - 1).clip(0, len(estimate_ts) - 1)
    nearest = np.minimum(np.abs(estimate_ts[hi] - query_ts), np.abs(estimate_ts[lo] - query_ts))
    return nearest <= tolerance_s


def count_estimated(estimate_ts: np.ndarray, query_ts: np.ndarray, tolerance_s: float) -> int:
    """How many of ``query_ts`` [M] have an ``estimate_ts`` [N] (sorted) within ``tolerance_s``."""
    return int(estimated_mask(estimate_ts, query_ts, tolerance_s).sum())


@dataclass(frozen=True)
class AlignedEstimate:
    """An estimate compared with the ground truth at the ground-truth frames (for metrics and plots).

    timestamps: [M] of the frames with ground truth; gt_world_from_cam: [M x 4 x 4];
    est_positions: [M x 3] estimated camera centres (interpolated, ends held) after the SE(3) alignment;
    position_errors: [M] metres after that alignment; rotation_errors: [M] radians after the rotation
    alignment; estimated: [M] bool, a real estimated pose within the match tolerance (not interpolated).
    """

    timestamps: np.ndarray
    gt_world_from_cam: np.ndarray
    est_world_from_cam: np.ndarray
    est_positions: np.ndarray
    position_errors: np.ndarray
    rotation_errors: np.ndarray
    estimated: np.ndarray


def _ground_truth(frames: pa.Table) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(all gt poses [N x 4 x 4], has_gt [N], frame timestamps [N]) in frame-index order."""
    gt_all, has_gt = column_to_matrices(frames.column("gt_world_from_cam"))
    frame_ts = np.asarray(frames.column("timestamp").to_numpy(), dtype=np.float64)
    order = np.argsort(np.asarray(frames.column("index").to_numpy()), kind="stable")
    return gt_all[order], has_gt[order], frame_ts[order]


def align_estimate(gt_ts: np.ndarray, gt: np.ndarray, estimate: Trajectory,
                   conf: EvaluateConfig = EvaluateConfig()) -> AlignedEstimate:
    """Interpolate ``estimate`` at the ground-truth timestamps (ends held) and align it (ETH3D's rules).

    Args:
        gt_ts: [M] timestamps of the frames with ground truth; gt: [M x 4 x 4] their world_from_cam.
        estimate: a non-empty, finite trajectory overlapping ``gt_ts``.
    """
    # the estimate's pose stamped t + offset is compared with the ground truth at t
    est, _ = interpolate_trajectory(estimate, gt_ts - conf.time_offset_s, max_gap=None, hold_ends=True)
    gt_pos, est_pos = gt[:, :3, 3], est[:, :3, 3]
    _, align = absolute_trajectory_error(gt_pos, est_pos, with_scale=False)
    aligned = align.apply(est_pos)
    rot_err, _ = rotation_errors(gt[:, :3, :3], est[:, :3, :3])
    return AlignedEstimate(
        timestamps=gt_ts, gt_world_from_cam=gt, est_world_from_cam=est, est_positions=aligned,
        position_errors=np.linalg.norm(gt_pos - aligned, axis=1), rotation_errors=rot_err,
        estimated=estimated_mask(estimate.timestamps, gt_ts, conf.match_tolerance_s),
    )


def compare_with_ground_truth(frames: pa.Table, estimate: Trajectory | None,
                              conf: EvaluateConfig = EvaluateConfig()) -> AlignedEstimate | None:
    """:func:`align_estimate` on a sequence's frames; None where :func:`evaluate_trajectory` would not
    evaluate (no ground truth, no or a non-finite estimate, no common time span)."""
    gt_all, has_gt, frame_ts = _ground_truth(frames)
    gt_ts, gt = frame_ts[has_gt], gt_all[has_gt]
    if not len(gt_ts) or estimate is None or len(estimate) == 0:
        return None
    if not np.isfinite(estimate.world_from_cam).all() or not np.isfinite(estimate.timestamps).all():
        return None
    if estimate.timestamps[-1] < gt_ts[0] or estimate.timestamps[0] > gt_ts[-1]:
        return None
    return align_estimate(gt_ts, gt, estimate, conf)


def clock_check(gt_ts: np.ndarray, gt: np.ndarray, estimate: Trajectory,
                conf: EvaluateConfig = EvaluateConfig()) -> tuple[float, float] | None:
    """The offset added to the estimate's timestamps (s, within +-``clock_search_s`` of ``time_offset_s``)
    that gives the lowest mean rotation error, and that error (radians); None without a search or without
    ground-truth frames inside the estimate's span at every offset.

    gt_ts: [M] timestamps of the frames with ground truth; gt: [M x 4 x 4]. Only frames whose shifted
    timestamps stay inside the estimate's span count, the same frames at every offset (held ends would
    favour offsets that compare more frames with a held pose)."""
    if conf.clock_search_s <= 0 or len(estimate) < 2:
        return None
    steps = int(round(conf.clock_search_s / conf.clock_step_s))
    offsets = conf.time_offset_s + conf.clock_step_s * np.arange(-steps, steps + 1)
    span = estimate.timestamps[[0, -1]]
    inside = (gt_ts - offsets.max() >= span[0]) & (gt_ts - offsets.min() <= span[1])
    if inside.sum() < 3:
        return None
    errors = []
    for offset in offsets:
        est, _ = interpolate_trajectory(estimate, gt_ts[inside] - offset, max_gap=None, hold_ends=True)
        errors.append(float(np.mean(rotation_errors(gt[inside, :3, :3], est[:, :3, :3])[0])))
    best = int(np.argmin(errors))
    return float(offsets[best]), errors[best]


def _empty_row(sequence: str, method: str, pass_: int | None, source: str) -> dict[str, Any]:
    return {
        "sequence": sequence,
        "method": method,
        "pass": pass_,
        "trajectory": source,
        "num_frames": 0,
        "num_estimated": 0,
        "ate_se3_cm": None,
        "ate_sim3_cm": None,
        "sim3_scale": None,
        "rpe_trans_cm": None,
        "rpe_rot_deg": None,
        "rot_err_mean_deg": None,
        "rot_err_median_deg": None,
        "trivial_ate_cm": None,
        "trivial": None,
        "clock_offset_s": None,
        "rot_err_mean_at_clock_offset_deg": None,
        "success": False,
        "error": None,
    }


def evaluate_trajectory(
    sequence: str,
    frames: pa.Table,
    estimate: Trajectory | None,
    *,
    method: str,
    pass_: int | None,
    source: str,
    conf: EvaluateConfig = EvaluateConfig(),
) -> dict[str, Any]:
    """One EVALUATIONS row (a dict keyed by the schema's column names) for ``estimate`` on ``sequence``.

    An unevaluable case -- no ground truth, no or an empty estimate, non-finite poses -- gives a row
    with ``success`` False and ``error`` saying why, not an exception. ``sim3_scale`` is the scale that
    maps the estimate onto the ground truth (null when all estimated positions coincide).

    Args:
        frames: FRAMES table of ``sequence`` (rows of other sequences are an error).
        estimate: world_from_cam poses with timestamps in the frames' clock, or None.
        source: the file or manifest the estimate came from, stored in the ``trajectory`` column.

    Raises:
        ValueError: ``frames`` holds rows of another sequence (a caller bug, not a data problem).
    """
    names = set(frames.column("sequence").unique().to_pylist())
    if names - {sequence}:
        raise ValueError(f"frames table holds sequences {sorted(names)}, expected only {sequence!r}")
    row = _empty_row(sequence, method, pass_, source)

    gt_all, has_gt, frame_ts = _ground_truth(frames)
    gt_ts, gt = frame_ts[has_gt], gt_all[has_gt]
    row["num_frames"] = int(has_gt.sum())

    def unevaluable(reason: str) -> dict[str, Any]:
        row["error"] = reason
        logger.warning("%s (%s): not evaluated: %s", sequence, method, reason)
        return row

    if row["num_frames"] == 0:
        return unevaluable("no frame has ground truth (test split, or outside the ground truth's time range)")
    if estimate is None or len(estimate) == 0:
        return unevaluable("no estimated poses")
    if not np.isfinite(estimate.world_from_cam).all() or not np.isfinite(estimate.timestamps).all():
        return unevaluable("the estimate has NaN or infinite values")
    if estimate.timestamps[-1] < gt_ts[0] or estimate.timestamps[0] > gt_ts[-1]:
        return unevaluable(
            f"estimate timestamps [{estimate.timestamps[0]:.3f}, {estimate.timestamps[-1]:.3f}] do not overlap "
            f"the ground truth's [{gt_ts[0]:.3f}, {gt_ts[-1]:.3f}]; is it in the same clock?"
        )

    aligned = align_estimate(gt_ts, gt, estimate, conf)
    row["num_estimated"] = int(aligned.estimated.sum())
    if row["num_estimated"] < row["num_frames"]:
        logger.warning(
            "%s (%s): %d of %d ground-truth frames have no estimated pose within %.0f ms of their image "
            "timestamp; they are interpolated or held (penalised) and the sequence cannot be a success",
            sequence, method, row["num_frames"] - row["num_estimated"], row["num_frames"],
            1000 * conf.match_tolerance_s,
        )
    est = aligned.est_world_from_cam
    gt_pos, est_pos = gt[:, :3, 3], est[:, :3, 3]

    row["ate_se3_cm"] = float(np.sqrt(np.mean(aligned.position_errors**2))) * M_TO_CM
    row["rot_err_mean_deg"] = float(np.degrees(np.mean(aligned.rotation_errors)))
    row["rot_err_median_deg"] = float(np.degrees(np.median(aligned.rotation_errors)))
    row["trivial_ate_cm"] = trivial_ate(gt_pos) * M_TO_CM
    row["trivial"] = bool(row["ate_se3_cm"] >= conf.trivial_fraction * row["trivial_ate_cm"])
    spread = float(np.mean(np.sum((est_pos - est_pos.mean(axis=0)) ** 2, axis=1)))
    if spread > DEGENERATE_VARIANCE:
        ate_sim3, sim3 = absolute_trajectory_error(gt_pos, est_pos, with_scale=True)
        row["ate_sim3_cm"], row["sim3_scale"] = ate_sim3 * M_TO_CM, sim3.scale

    est_all = np.full_like(gt_all, np.nan)
    est_all[has_gt] = est
    pair = np.flatnonzero(has_gt[:-1] & has_gt[1:])
    if len(pair):
        trans, rot = relative_pose_errors(gt_all[pair], gt_all[pair + 1], est_all[pair], est_all[pair + 1])
        row["rpe_trans_cm"] = float(np.sqrt(np.mean(trans**2))) * M_TO_CM
        row["rpe_rot_deg"] = float(np.degrees(np.sqrt(np.mean(rot**2))))

    clock = clock_check(gt_ts, gt, estimate, conf)
    if clock is not None:
        row["clock_offset_s"], row["rot_err_mean_at_clock_offset_deg"] = clock[0], float(np.degrees(clock[1]))
        if row["rot_err_mean_at_clock_offset_deg"] < 0.8 * row["rot_err_mean_deg"] and row["rot_err_mean_deg"] > 0.1:
            logger.info("%s (%s): the mean rotation error is lowest (%.2f deg, not %.2f) with %+.1f ms added to the "
                        "estimate's timestamps: the images' clock and the ground truth's may differ "
                        "(evaluate.time_offset_s applies an offset)", sequence, method,
                        row["rot_err_mean_at_clock_offset_deg"], row["rot_err_mean_deg"], 1000 * clock[0])

    row["success"] = bool(
        row["ate_se3_cm"] < conf.success_threshold_cm and row["num_estimated"] == row["num_frames"]
    )
    logger.info(
        "%s (%s): ATE SE(3) %.3f cm (trivial reference %.3f cm%s), Sim(3) %s cm, rotation %.2f deg, "
        "%d/%d frames estimated: %s",
        sequence, method, row["ate_se3_cm"], row["trivial_ate_cm"], ", trivial" if row["trivial"] else "",
        "n/a" if row["ate_sim3_cm"] is None else f"{row['ate_sim3_cm']:.3f}", row["rot_err_mean_deg"],
        row["num_estimated"], row["num_frames"], "success" if row["success"] else "fail",
    )
    return row


def evaluate_tum_file(
    sequence: str,
    frames: pa.Table,
    path: str | os.PathLike[str],
    *,
    method: str,
    pass_: int | None = None,
    conf: EvaluateConfig = EvaluateConfig(),
) -> dict[str, Any]:
    """Score any TUM trajectory file (``timestamp tx ty tz qx qy qz qw``, world_from_cam) on ``sequence``.

    Raises:
        InputError: the file is missing or malformed (naming the file and line).
    """
    estimate = read_tum_trajectory(path)
    return evaluate_trajectory(
        sequence, frames, estimate, method=method, pass_=pass_, source=str(Path(path)), conf=conf
    )
