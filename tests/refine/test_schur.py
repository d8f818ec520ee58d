"""The chunked Schur elimination equals the dense reduction it replaces."""

import numpy as np
import pytest

import stages.refine.schur as schur_module
from stages.refine.schur import PointSchur


def _problem(rng: np.random.Generator, frames: int, points: int, shared_rows: int):
    """Tracks of 2-6 consecutive frames (a few spanning far apart, like loops), blocks of 6 pose rows plus
    ``shared_rows`` rows that every observation touches (a calibration)."""
    obs_frame, obs_point = [], []
    for p in range(points):
        start = int(rng.integers(0, frames - 6))
        length = int(rng.integers(2, 7))
        seen = list(range(start, start + length))
        if p % 17 == 0:
            seen.append(int(rng.integers(0, frames)))
        for f in sorted(set(seen)):
            obs_frame.append(f)
            obs_point.append(p)
    obs_frame, obs_point = np.array(obs_frame), np.array(obs_point)
    size = 6 * frames + shared_rows
    rows = 6 * obs_frame[:, None] + np.arange(6)
    if shared_rows:
        rows = np.concatenate([rows, np.broadcast_to(6 * frames + np.arange(shared_rows), (len(rows), shared_rows))], 1)
    blocks = rng.normal(size=(len(rows), rows.shape[1], 3))
    A = rng.normal(size=(points, 3, 3))
    Hll_inv = np.linalg.inv(A @ np.swapaxes(A, 1, 2) + 3 * np.eye(3))
    return rows, obs_point, size, blocks, Hll_inv


@pytest.mark.parametrize("advantage", [0.0, 30.0, 1e12])  # all sparse, the default mix, all dense chunks
@pytest.mark.parametrize("shared_rows", [0, 8])
def test_reduction_matches_dense_products(shared_rows: int, advantage: float, monkeypatch) -> None:
    monkeypatch.setattr(schur_module, "DENSE_ADVANTAGE", advantage)
    rng = np.random.default_rng(3)
    frames, points = 20, 600
    rows, obs_point, size, blocks, Hll_inv = _problem(rng, frames, points, shared_rows)
    gl = rng.normal(size=(points, 3))
    dense = np.zeros((size, 3 * points))
    for o in range(len(rows)):
        dense[np.ix_(rows[o], 3 * obs_point[o] + np.arange(3))] += blocks[o]
    inverse = np.zeros((3 * points, 3 * points))
    for p in range(points):
        inverse[3 * p:3 * p + 3, 3 * p:3 * p + 3] = Hll_inv[p]
    schur = PointSchur(rows, obs_point, points, size, chunk_points=64)
    if advantage == 0.0:
        assert not schur.chunks
    if advantage == 1e12:
        assert not len(schur.sparse_obs)
    reduction, rhs = schur.reduce(blocks, Hll_inv, gl)
    np.testing.assert_allclose(reduction, dense @ inverse @ dense.T, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(rhs, dense @ inverse @ gl.ravel(), rtol=1e-10, atol=1e-10)
    x = rng.normal(size=size)
    np.testing.assert_allclose(schur.transpose_times(blocks, x).ravel(), dense.T @ x, rtol=1e-10, atol=1e-10)


def test_unobserved_points_are_left_alone() -> None:
    rows = 6 * np.array([0, 1])[:, None] + np.arange(6)
    schur = PointSchur(rows, np.array([2, 2]), num_points=4, size=12)
    blocks = np.ones((2, 6, 3))
    reduction, rhs = schur.reduce(blocks, np.broadcast_to(np.eye(3), (4, 3, 3)).copy(), np.ones((4, 3)))
    assert np.allclose(reduction, 3.0) and np.allclose(rhs, 3.0)
    out = schur.transpose_times(blocks, np.ones(12))
    assert np.allclose(out[[0, 1, 3]], 0.0) and np.allclose(out[2], 12.0)
