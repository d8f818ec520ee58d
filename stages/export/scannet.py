"""The ScanNet layout: ``pose/<i>.txt`` (4x4 camera-to-world) and ``intrinsic/`` 4x4 matrices.

ScanNet's loaders back-project integer pixel indices with these intrinsics, i.e. the centre of the
top-left pixel is (0, 0) as in ETH3D, so fx fy cx cy are written unchanged. Depth is registered to
colour, so the depth intrinsics equal the colour ones and both extrinsics are the identity.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from manifests import atomic_write_text

from .inputs import PosedFrames
from .paths import atomic_dir, sequence_dir

logger = logging.getLogger("syncpose.export")


def format_matrix(matrix: np.ndarray) -> str:
    """A 4x4 matrix as four lines of space-separated numbers (ScanNet's text layout)."""
    return "".join(" ".join(f"{v:.9f}" for v in row) + "\n" for row in np.asarray(matrix, dtype=np.float64))


def intrinsic_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """[4 x 4] ScanNet intrinsic matrix: K in the top-left 3x3, 1 at (3, 3)."""
    K = np.eye(4)
    K[0, 0], K[1, 1], K[0, 2], K[1, 2] = fx, fy, cx, cy
    return K


def write_scannet(posed: PosedFrames, out_dir: Path, frame_indices: Sequence[int] = ()) -> list[Path]:
    """Write the ScanNet pose and intrinsic files for the posed frames; returns the files written.

    Every frame of ``frame_indices`` (all frames of the sequence) gets ``pose/<i>.txt``: frames without
    a pose get a matrix of ``-inf``, as ScanNet marks its invalid poses, so loaders that walk 0..N-1 keep
    their frames aligned.

    Raises:
        ValueError: the frames do not share one set of intrinsics (ScanNet has one file per scene).
    """
    seq_dir = sequence_dir(out_dir, posed.sequence)
    intrinsics = posed.intrinsics()
    if len(posed) and not np.all(intrinsics == intrinsics[0]):
        raise ValueError(f"{posed.sequence}: frames have different intrinsics; the ScanNet layout holds one set")
    written = []
    # The pose folder is replaced as a whole, so poses of an earlier export cannot linger.
    poses = {int(i): T for i, T in zip(posed.frame_index, posed.world_from_cam)}
    invalid = np.full((4, 4), -np.inf)
    with atomic_dir(seq_dir / "pose") as tmp:
        for index in sorted(set(poses) | {int(i) for i in frame_indices}):
            atomic_write_text(tmp / f"{index}.txt", format_matrix(poses.get(index, invalid)))
            written.append(seq_dir / "pose" / f"{index}.txt")
    if len(posed):
        K = format_matrix(intrinsic_matrix(*intrinsics[0, 2:]))
        identity = format_matrix(np.eye(4))
        for name, text in (
            ("intrinsic_color.txt", K),
            ("intrinsic_depth.txt", K),
            ("extrinsic_color.txt", identity),
            ("extrinsic_depth.txt", identity),
        ):
            written.append(atomic_write_text(seq_dir / "intrinsic" / name, text))
    logger.info("%s: wrote %d ScanNet poses to %s", posed.sequence, len(posed), seq_dir / "pose")
    return written
