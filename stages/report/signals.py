"""Ground-truth-free per-frame signals of one sequence, from its pairs and its final poses.

For every frame: how many accepted pairs (synchronization edges) touch it, and how well those pairs agree
with the final poses (the translation and rotation gap between a pair's measured cam_i_from_cam_j and the
one the poses imply, median over the frame's pairs). A frame few pairs hold, or whose pairs disagree with
the solution, is where a trajectory breaks; this needs no ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from manifests import column_to_matrices


@dataclass(frozen=True)
class FrameSignals:
    """Per-frame arrays of length N (frames in index order); residuals NaN where no pair touches a frame."""

    frame_index: np.ndarray  # [N] int
    pair_count: np.ndarray  # [N] int, accepted pairs with a synchronization weight > 0
    residual_m: np.ndarray  # [N] float, median translation gap of those pairs to the final poses
    residual_deg: np.ndarray  # [N] float, median rotation gap

    @property
    def median_residual_m(self) -> float | None:
        finite = self.residual_m[np.isfinite(self.residual_m)]
        return float(np.median(finite)) if len(finite) else None


def pair_gaps(cam_i_from_cam_j: np.ndarray, world_from_i: np.ndarray, world_from_j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gap between measured [P x 4 x 4] relative poses and those of world_from_i/j [P x 4 x 4]: (metres [P], degrees [P])."""
    implied = np.linalg.inv(world_from_i) @ world_from_j
    delta = np.linalg.inv(implied) @ cam_i_from_cam_j
    trans = np.linalg.norm(delta[:, :3, 3], axis=1)
    cos = np.clip((np.trace(delta[:, :3, :3], axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    return trans, np.degrees(np.arccos(cos))


def frame_signals(frame_index: np.ndarray, world_from_cam: np.ndarray, pairs: pa.Table | None) -> FrameSignals:
    """Per-frame pair count and residuals for frames ``frame_index`` [N] with poses [N x 4 x 4].

    ``pairs`` is a PAIRS table (the synchronization's, else the first registration's); None gives zero
    counts and NaN residuals.
    """
    frame_index = np.asarray(frame_index, dtype=np.int64)
    n = len(frame_index)
    count = np.zeros(n, dtype=np.int64)
    res_m = np.full(n, np.nan)
    res_deg = np.full(n, np.nan)
    if pairs is None or pairs.num_rows == 0 or n == 0:
        return FrameSignals(frame_index, count, res_m, res_deg)
    accepted = np.asarray(pairs.column("accepted").to_pylist(), dtype=bool)
    accepted &= np.asarray(pairs.column("confidence").to_numpy(zero_copy_only=False), dtype=np.float64) > 0
    row = {int(f): r for r, f in enumerate(frame_index)}
    i = np.asarray(pairs.column("i").to_numpy(), dtype=np.int64)
    j = np.asarray(pairs.column("j").to_numpy(), dtype=np.int64)
    known = np.asarray([a in row and b in row for a, b in zip(i, j)], dtype=bool)
    keep = accepted & known
    if not keep.any():
        return FrameSignals(frame_index, count, res_m, res_deg)
    ri = np.asarray([row[int(a)] for a in i[keep]])
    rj = np.asarray([row[int(b)] for b in j[keep]])
    rel, _ = column_to_matrices(pairs.column("cam_i_from_cam_j").filter(pa.array(keep)))
    gap_m, gap_deg = pair_gaps(rel, world_from_cam[ri], world_from_cam[rj])
    ends = np.concatenate([ri, rj])
    np.add.at(count, ends, 1)
    both_m, both_deg = np.concatenate([gap_m, gap_m]), np.concatenate([gap_deg, gap_deg])
    order = np.argsort(ends, kind="stable")
    ends, both_m, both_deg = ends[order], both_m[order], both_deg[order]
    starts = np.searchsorted(ends, np.arange(n))
    stops = np.searchsorted(ends, np.arange(n), side="right")
    for f in np.flatnonzero(stops > starts):
        res_m[f] = np.median(both_m[starts[f]:stops[f]])
        res_deg[f] = np.median(both_deg[starts[f]:stops[f]])
    return FrameSignals(frame_index, count, res_m, res_deg)
