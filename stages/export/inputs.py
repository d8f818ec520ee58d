"""Join a sequence's FRAMES and POSES tables into the per-frame arrays every exporter needs.

Also builds a POSES table from the ground truth in FRAMES, so the exporters double as dataset
converters.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from manifests import column_to_matrices, matrices_to_column, to_table

logger = logging.getLogger("syncpose.export")

TIMESTAMP_TOLERANCE_S = 1e-6  # a pose's timestamp must be its frame's, up to float printing
ROTATION_TOLERANCE = 1e-6  # |R^T R - I|, |det R - 1| and |bottom row - (0 0 0 1)| allowed in a pose


@dataclass(frozen=True)
class PosedFrames:
    """The frames of one sequence that have a pose, in frame order (all arrays have length N).

    world_from_cam: [N x 4 x 4] float64; intrinsics fx fy cx cy in the ETH3D pixel convention ((0, 0) is
    the centre of the top-left pixel); paths absolute; ``num_skipped`` frames had no pose.
    """

    sequence: str
    frame_index: np.ndarray
    timestamp: np.ndarray
    world_from_cam: np.ndarray
    rgb_path: list[str]
    depth_path: list[str]
    width: np.ndarray
    height: np.ndarray
    fx: np.ndarray
    fy: np.ndarray
    cx: np.ndarray
    cy: np.ndarray
    depth_scale: np.ndarray
    num_skipped: int

    def __len__(self) -> int:
        return len(self.frame_index)

    def intrinsics(self) -> np.ndarray:
        """[N x 6] (width, height, fx, fy, cx, cy) per frame."""
        return np.stack([self.width, self.height, self.fx, self.fy, self.cx, self.cy], axis=1).astype(np.float64)


def _single_value(table: pa.Table, column: str, what: str) -> str:
    values = table.column(column).unique().to_pylist()
    if len(values) != 1:
        raise ValueError(f"{what} must hold exactly one {column}, found {sorted(map(str, values))}")
    return values[0]


def check_rigid(world_from_cam: np.ndarray, what: str) -> None:
    """Raise ValueError if any of [N x 4 x 4] is not a finite rigid transform (rotation + translation)."""
    T = np.asarray(world_from_cam, dtype=np.float64)
    bad = ~np.isfinite(T).all(axis=(1, 2))
    R = T[:, :3, :3]
    with np.errstate(invalid="ignore"):
        ortho = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2))
        det = np.linalg.det(np.where(np.isfinite(R), R, 0.0))
    bad |= ~(ortho <= ROTATION_TOLERANCE) | ~(np.abs(det - 1) <= ROTATION_TOLERANCE)
    bad |= ~(np.abs(T[:, 3] - [0, 0, 0, 1]).max(axis=1) <= ROTATION_TOLERANCE)
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{what}: {int(bad.sum())} pose(s) are not rigid transforms, first at row {first}")


def join_frames_and_poses(frames: pa.Table, poses: pa.Table) -> PosedFrames:
    """Match POSES rows to FRAMES rows by frame index; frames without a pose are left out (and counted).

    Raises:
        ValueError: empty frames; several sequences, methods or passes; a pose for a frame index the
            frames do not have, twice for one frame, or with another timestamp; a non-rigid pose.
    """
    if frames.num_rows == 0:
        raise ValueError("frames table is empty: nothing to export")
    sequence = _single_value(frames, "sequence", "frames table")
    if poses.num_rows:
        pose_seq = _single_value(poses, "sequence", "poses table")
        if pose_seq != sequence:
            raise ValueError(f"poses are for sequence {pose_seq!r} but frames are for {sequence!r}")
        _single_value(poses, "method", "poses table")
        _single_value(poses, "pass", "poses table")

    frame_index = np.asarray(frames.column("index").to_numpy(), dtype=np.int64)
    row_of_frame = {int(i): r for r, i in enumerate(frame_index)}
    if len(row_of_frame) != len(frame_index):
        raise ValueError(f"frames table of {sequence!r} repeats a frame index")
    pose_index = np.asarray(poses.column("frame_index").to_numpy(), dtype=np.int64)
    unknown = sorted(set(pose_index.tolist()) - set(row_of_frame))
    if unknown:
        raise ValueError(f"poses of {sequence!r} refer to frame indices the frames table lacks: {unknown[:5]}")
    if len(set(pose_index.tolist())) != len(pose_index):
        raise ValueError(f"poses of {sequence!r} give more than one pose for a frame")
    mats, _ = column_to_matrices(poses.column("world_from_cam"))
    check_rigid(mats, f"poses of {sequence!r}")

    rows = np.asarray([row_of_frame[int(i)] for i in pose_index], dtype=np.int64)
    order = np.argsort(frame_index[rows], kind="stable")
    rows, mats = rows[order], mats[order]
    pose_ts = np.asarray(poses.column("timestamp").to_numpy(), dtype=np.float64)[order]
    frame_ts = np.asarray(frames.column("timestamp").to_numpy(), dtype=np.float64)
    off = np.abs(pose_ts - frame_ts[rows]) > TIMESTAMP_TOLERANCE_S
    if off.any():
        k = int(np.flatnonzero(off)[0])
        raise ValueError(
            f"poses of {sequence!r}: frame {int(frame_index[rows[k]])} has timestamp {pose_ts[k]} in poses but "
            f"{frame_ts[rows[k]]} in frames"
        )

    def col(name: str, dtype: type) -> np.ndarray:
        return np.asarray(frames.column(name).to_numpy(), dtype=dtype)[rows]

    rgb = frames.column("rgb_path").to_pylist()
    depth = frames.column("depth_path").to_pylist()
    skipped = frames.num_rows - len(rows)
    if skipped:
        logger.info("%s: %d of %d frames have no pose and are not exported", sequence, skipped, frames.num_rows)
    return PosedFrames(
        sequence=sequence,
        frame_index=frame_index[rows],
        timestamp=frame_ts[rows],
        world_from_cam=mats,
        rgb_path=[rgb[r] for r in rows],
        depth_path=[depth[r] for r in rows],
        width=col("width", np.int64),
        height=col("height", np.int64),
        fx=col("fx", np.float64),
        fy=col("fy", np.float64),
        cx=col("cx", np.float64),
        cy=col("cy", np.float64),
        depth_scale=col("depth_scale", np.float64),
        num_skipped=skipped,
    )


def poses_from_ground_truth(frames: pa.Table) -> pa.Table:
    """A POSES table (method "gt", pass 0, confidence null) with one row per frame that has ground truth."""
    mats, valid = column_to_matrices(frames.column("gt_world_from_cam"))
    keep = pa.array(valid)
    sub = frames.filter(keep)
    return to_table(
        "poses",
        {
            "sequence": sub.column("sequence"),
            "frame_index": sub.column("index"),
            "timestamp": sub.column("timestamp"),
            "world_from_cam": matrices_to_column(mats[valid]),
            "method": ["gt"] * sub.num_rows,
            "pass": [0] * sub.num_rows,
        },
    )
