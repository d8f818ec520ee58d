"""The dense odometry's block reductions (decimated images) against plain reductions over the block axes."""

from __future__ import annotations

import numpy as np
import pytest

from stages.refine.odometry import _block_depth, _block_mean


def _reference_depth(depth: np.ndarray, step: int) -> np.ndarray:
    h, w = depth.shape[0] // step, depth.shape[1] // step
    blocks = depth[: h * step, : w * step].reshape(h, step, w, step)
    lo, hi = blocks.min(axis=(1, 3)), blocks.max(axis=(1, 3))
    return np.where((lo > 0) & (hi - lo <= 0.05 * lo), blocks.mean(axis=(1, 3)), 0.0).astype(np.float32)


@pytest.mark.parametrize("step", [2, 3])
def test_block_reductions_match_the_block_axes(step: int) -> None:
    rng = np.random.default_rng(step)
    depth = (np.linspace(1.0, 3.0, 83)[None, :] + rng.normal(0.0, 0.01, (61, 83))).astype(np.float32)
    depth[rng.random(depth.shape) < 0.05] = 0.0  # holes
    depth[21:40, 31:50] *= 1.3  # a step that cuts through blocks
    grey = rng.integers(0, 256, (61, 83)).astype(np.float32)
    h, w = 61 // step, 83 // step
    mean = grey[: h * step, : w * step].reshape(h, step, w, step).mean(axis=(1, 3))
    got_depth, got_grey = _block_depth(depth, step), _block_mean(grey, step)
    assert got_depth.shape == (h, w) and got_depth.dtype == np.float32 and got_grey.shape == (h, w)
    want = _reference_depth(depth, step)
    np.testing.assert_array_equal(got_depth > 0, want > 0)  # the same blocks kept ...
    assert 0.3 < np.mean(want > 0) < 0.95  # ... some of them, not all
    if step == 2:  # the order of numpy's mean over 2 x 2 blocks: bit for bit
        np.testing.assert_array_equal(got_depth, want)
        np.testing.assert_array_equal(got_grey, mean)
    np.testing.assert_allclose(got_depth, want, rtol=1e-6)
    np.testing.assert_allclose(got_grey, mean, rtol=1e-6)
