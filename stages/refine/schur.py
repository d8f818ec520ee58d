"""The point blocks of a bundle adjustment's normal equations, eliminated by the Schur complement.

The unknowns are a few hundred camera parameters (6 per frame, sometimes a calibration) and thousands of
3D points. Each observation o couples the rows ``rows[o]`` [k] of the camera vector with its point's 3
columns through a block B_o [k x 3]; the points' own blocks Hll [T x 3 x 3] are independent. Eliminating the
points leaves the reduced camera matrix H - sum_p Hpl_p Hll_p^-1 Hpl_p^T.

A general sparse product (Hpl Hll^-1 Hpl^T with scipy) spends most of its time on index bookkeeping. Here the
points are sorted by the first camera row that sees them and cut into chunks; a video's tracks are short,
so a chunk touches only a few frames, and its share of the reduction is one dense matrix product on those
rows. The structure is built once per problem and reused by every iteration and damping retry.
"""

from __future__ import annotations

import numpy as np

SPAN_CLASSES = np.array([24, 72, 192, 480])  # row distances (6 rows a frame: 4, 12, 32, 80 frames)


class PointSchur:
    """Schur elimination of the point blocks for a fixed observation structure.

    rows: [O x k] camera-vector rows of each observation's block (duplicates within an observation not
    allowed; the same row may appear in many observations); points: [O] point index of each observation;
    num_points: T; size: length of the camera vector; chunk_points: points per dense product."""

    def __init__(self, rows: np.ndarray, points: np.ndarray, num_points: int, size: int,
                 chunk_points: int = 256) -> None:
        rows = np.asarray(rows, dtype=np.int64)
        points = np.asarray(points, dtype=np.int64)
        self.rows, self.points, self.num_points, self.size = rows, points, num_points, size
        self.k = rows.shape[1]
        low = rows.min(1) if len(rows) else np.zeros(0, dtype=np.int64)
        first = np.full(num_points, size, dtype=np.int64)
        last = np.zeros(num_points, dtype=np.int64)
        np.minimum.at(first, points, low)
        np.maximum.at(last, points, low)
        # points by how far apart their first and last rows are (in classes), then by their first row: a chunk
        # then spans about one class's width of rows
        span_class = np.searchsorted(SPAN_CLASSES, np.maximum(last - first, 0))
        order = np.lexsort((first, span_class))
        rank = np.empty(num_points, dtype=np.int64)
        rank[order] = np.arange(num_points)
        obs_rank = rank[points]
        obs_order = np.argsort(obs_rank, kind="stable")
        bounds = np.searchsorted(obs_rank[obs_order], np.arange(0, num_points + chunk_points, chunk_points))
        self.chunks: list[tuple[np.ndarray, np.ndarray, np.ndarray, int]] = []
        for lo, hi in zip(bounds[:-1], bounds[1:]):
            if hi <= lo:
                continue
            obs = obs_order[lo:hi]
            local_rows, inverse = np.unique(rows[obs], return_inverse=True)
            inverse = inverse.reshape(len(obs), self.k)
            local_point = obs_rank[obs] - obs_rank[obs].min()
            width = 3 * (int(local_point.max()) + 1)
            # flat positions of each block entry in the chunk's dense [rows x 3 points] matrix
            flat = (inverse[:, :, None] * width + 3 * local_point[:, None, None] + np.arange(3)).ravel()
            self.chunks.append((obs, local_rows, flat, width))

    def reduce(self, blocks: np.ndarray, Hll_inv: np.ndarray, gl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """blocks [O x k x 3] (the observations' Hpl blocks), Hll_inv [T x 3 x 3], gl [T x 3] ->
        (sum_p Hpl_p Hll_p^-1 Hpl_p^T [size x size], Hpl Hll^-1 gl [size])."""
        Y = blocks @ Hll_inv[self.points]  # [O x k x 3]
        reduction = np.zeros((self.size, self.size))
        for obs, local_rows, flat, width in self.chunks:
            n = len(local_rows) * width
            Yc = np.bincount(flat, Y[obs].ravel(), minlength=n).reshape(len(local_rows), width)
            Bc = np.bincount(flat, blocks[obs].ravel(), minlength=n).reshape(len(local_rows), width)
            reduction[np.ix_(local_rows, local_rows)] += Yc @ Bc.T
        z = (blocks @ (Hll_inv @ gl[:, :, None])[self.points])[:, :, 0]  # [O x k]
        rhs = np.bincount(self.rows.ravel(), z.ravel(), minlength=self.size)
        return reduction, rhs

    def transpose_times(self, blocks: np.ndarray, x: np.ndarray) -> np.ndarray:
        """blocks [O x k x 3], x [size] -> Hpl^T x as [T x 3]."""
        per_obs = np.einsum("oki,ok->oi", blocks, x[self.rows])
        out = np.zeros((self.num_points, 3))
        for c in range(3):
            out[:, c] = np.bincount(self.points, per_obs[:, c], minlength=self.num_points)
        return out
