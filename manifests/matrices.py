"""Conversion between manifest matrix columns (row-major lists of 16) and numpy 4x4 arrays."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pyarrow as pa


def matrices_to_column(matrices: np.ndarray | Sequence[np.ndarray | None]) -> list[list[float] | None]:
    """[N x 4 x 4] matrices (or a list with None for missing ones) -> list of row-major 16-lists."""
    out: list[list[float] | None] = []
    for m in matrices:
        if m is None:
            out.append(None)
            continue
        arr = np.asarray(m, dtype=np.float64)
        if arr.shape != (4, 4):
            raise ValueError(f"expected a 4x4 matrix, got shape {arr.shape}")
        out.append(arr.reshape(16).tolist())
    return out


def column_to_matrices(column: pa.Array | pa.ChunkedArray) -> tuple[np.ndarray, np.ndarray]:
    """A matrix column -> ([N x 4 x 4] float64 with NaN rows where null, [N] bool valid mask)."""
    if isinstance(column, pa.ChunkedArray):
        column = column.combine_chunks()
    valid = ~np.asarray(column.is_null().to_numpy(zero_copy_only=False), dtype=bool)
    out = np.full((len(column), 4, 4), np.nan)
    if valid.any():
        flat = column.filter(pa.array(valid)).flatten().to_numpy(zero_copy_only=False)
        out[valid] = np.asarray(flat, dtype=np.float64).reshape(-1, 4, 4)
    return out, valid
