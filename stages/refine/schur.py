"""The point blocks of a bundle adjustment's normal equations, eliminated by the Schur complement.

The unknowns are a few hundred camera parameters (6 per frame, sometimes a calibration) and thousands of
3D points. Each observation o couples the rows ``rows[o]`` [k] of the camera vector with its point's 3
columns through a block B_o [k x 3]; the points' own blocks Hll [T x 3 x 3] are independent. Eliminating the
points leaves the reduced camera matrix H - sum_p Hpl_p Hll_p^-1 Hpl_p^T.

A general sparse product (Hpl Hll^-1 Hpl^T with scipy) spends most of its time on index bookkeeping. Here the
points are sorted by how far apart their first and last rows are (in classes), then by their first row,
and cut into chunks; most of a video's tracks are short, so a chunk touches only a few frames, and its share
of the reduction is one dense matrix product on those rows. A chunk whose points see only a small part of
its rows (long tracks seen by few of many frames) would waste that product: such chunks go to one sparse
product instead (``DENSE_ADVANTAGE``). The structure is built once per problem and reused by every
iteration and damping retry.

Measured on two windows (one reduction, 2 cores): 150 frames at 640x480 with 109,447 observations of 14,435
tracks, scipy 0.85 s, dense chunks alone 0.22 s, this mix 0.23 s; 200 frames at 160x120 with 24,633
observations of 5,178 tracks, scipy 0.12 s, dense chunks alone 0.21 s, this mix 0.12 s (all sparse).
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import csr_matrix

DENSE_ADVANTAGE = 30.0  # how much more work per entry a chunk's dense product may do than the sparse one
SPAN_CLASSES = np.array([24, 72, 192, 480])  # row distances (6 rows a frame: 4, 12, 32, 80 frames)


def sum_blocks(values: np.ndarray, index: np.ndarray, count: int) -> np.ndarray:
    """Sum [O x a x b] blocks into [count x a x b] by index [O]."""
    flat = values.reshape(len(values), -1)
    out = np.stack([np.bincount(index, flat[:, j], minlength=count) for j in range(flat.shape[1])], 1)
    return out.reshape((count,) + values.shape[1:])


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
        track_length = np.bincount(points, minlength=num_points)
        self.chunks: list[tuple[np.ndarray, np.ndarray, np.ndarray, int]] = []
        sparse_obs = []
        for lo, hi in zip(bounds[:-1], bounds[1:]):
            if hi <= lo:
                continue
            obs = obs_order[lo:hi]
            local_rows, inverse = np.unique(rows[obs], return_inverse=True)
            local_point = obs_rank[obs] - obs_rank[obs].min()
            width = 3 * (int(local_point.max()) + 1)
            # A chunk whose points see few of its many rows wastes the dense product: it goes to the sparse one.
            pair_work = float(np.sum(track_length[np.unique(points[obs])] ** 2)) * self.k ** 2 * 3
            if len(local_rows) ** 2 * width > DENSE_ADVANTAGE * pair_work:
                sparse_obs.append(obs)
                continue
            inverse = inverse.reshape(len(obs), self.k)
            # flat positions of each block entry in the chunk's dense [rows x 3 points] matrix
            flat = (inverse[:, :, None] * width + 3 * local_point[:, None, None] + np.arange(3)).ravel()
            self.chunks.append((obs, local_rows, flat, width))
        self.sparse_obs = np.sort(np.concatenate(sparse_obs)) if sparse_obs else np.zeros(0, dtype=np.int64)
        if len(self.sparse_obs):
            sub_rows, sub_points = rows[self.sparse_obs], points[self.sparse_obs]
            sparse_points, point_index = np.unique(sub_points, return_inverse=True)
            r = np.broadcast_to(sub_rows[:, :, None], (len(sub_rows), self.k, 3)).ravel()
            c = np.broadcast_to((3 * point_index)[:, None, None] + np.arange(3), (len(sub_rows), self.k, 3)).ravel()
            width = 3 * len(sparse_points)
            # the CSR structure once: block entries that share a slot (a row every observation has) are summed
            slots, self._sparse_slot = np.unique(r * width + c, return_inverse=True)
            indptr = np.searchsorted(slots // width, np.arange(size + 1))
            self._sparse_pattern = (slots % width, indptr, (size, width))

    def reduce(self, blocks: np.ndarray, Hll_inv: np.ndarray, gl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """blocks [O x k x 3] (the observations' Hpl blocks), Hll_inv [T x 3 x 3], gl [T x 3] ->
        (sum_p Hpl_p Hll_p^-1 Hpl_p^T [size x size], Hpl Hll^-1 gl [size])."""
        Y = blocks @ Hll_inv[self.points]  # [O x k x 3]
        reduction = np.zeros((self.size, self.size))
        if len(self.sparse_obs):
            indices, indptr, shape = self._sparse_pattern
            n = len(indices)
            Hpl = csr_matrix((np.bincount(self._sparse_slot, blocks[self.sparse_obs].ravel(), n), indices, indptr),
                             shape=shape)
            Yp = csr_matrix((np.bincount(self._sparse_slot, Y[self.sparse_obs].ravel(), n), indices, indptr),
                            shape=shape)
            reduction += (Yp @ Hpl.T).toarray()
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
        return sum_blocks(np.einsum("oki,ok->oi", blocks, x[self.rows]), self.points, self.num_points)
