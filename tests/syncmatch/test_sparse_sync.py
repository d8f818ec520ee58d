import numpy as np
import pytest
import scipy.linalg
import torch

from syncmatch.geometry import pose_errors, relative_transforms
from syncmatch.sparse_sync import block_banded_cholesky, block_banded_solve, synchronize_sparse
from syncmatch.synchronization import SynchronizationError, synchronize, synchronize_chain

from .helpers import noisy_relative, random_poses, trajectory, window_pairs


def _random_band(generator, n, w, b):
    """A random SPD block-banded matrix, as band and as dense."""
    dense = torch.zeros(n * b, n * b, dtype=torch.float64)
    for r in range(n):
        for k in range(1, w + 1):
            if r - k >= 0:
                block = torch.randn(b, b, generator=generator, dtype=torch.float64)
                dense[r * b:(r + 1) * b, (r - k) * b:(r - k + 1) * b] = block
    dense = dense + dense.t() + torch.eye(n * b, dtype=torch.float64) * (4.0 * (2 * w + 1) * b)
    band = torch.zeros(n, w + 1, b, b, dtype=torch.float64)
    for r in range(n):
        for k in range(0, min(w, r) + 1):
            band[r, k] = dense[r * b:(r + 1) * b, (r - k) * b:(r - k + 1) * b]
    return band, dense


@pytest.mark.parametrize("n,w,b", [(9, 1, 1), (12, 3, 3), (7, 6, 3), (5, 8, 2)])
def test_block_banded_cholesky_matches_dense_factorisation(n, w, b):
    g = torch.Generator().manual_seed(40 + n)
    band, dense = _random_band(g, n, w, b)
    factor = block_banded_cholesky(band)
    ref = torch.linalg.cholesky(dense)
    for r in range(n):
        for k in range(min(w, r) + 1):
            assert torch.allclose(factor[r, k], ref[r * b:(r + 1) * b, (r - k) * b:(r - k + 1) * b], atol=1e-10)
    rhs = torch.randn(n, b, 3, generator=g, dtype=torch.float64)
    x = block_banded_solve(factor, rhs)
    expected = scipy.linalg.solve(dense.numpy(), rhs.reshape(n * b, 3).numpy(), assume_a="pos")
    assert np.allclose(x.reshape(n * b, 3).numpy(), expected, atol=1e-10)


def test_sparse_agrees_with_dense_squaring_on_small_problems():
    g = torch.Generator().manual_seed(41)
    for n, window in [(5, 5), (8, 3), (12, 12)]:
        poses = random_poses(n, g)
        pairs = window_pairs(n, window)
        conf = torch.rand(len(pairs), generator=g, dtype=torch.float64) + 0.2
        clean = relative_transforms(poses, pairs)
        dense = synchronize(n, pairs, clean, conf).world_from_cam
        sparse = synchronize_sparse(n, pairs, clean, conf)
        assert torch.allclose(dense, sparse, atol=1e-9)
        noisy = noisy_relative(poses, pairs, 2.0, 0.05, g)
        dense = synchronize(n, pairs, noisy, conf).world_from_cam
        sparse = synchronize_sparse(n, pairs, noisy, conf)
        rot_diff, trans_diff = pose_errors(sparse, dense)
        rot_err, trans_err = pose_errors(dense, poses)
        assert rot_diff.max() < 0.05 * 2.0  # a twentieth of the injected rotation noise
        assert trans_diff.max() < 0.25 * trans_err.max()


def test_sparse_handles_5000_frames_and_beats_chaining():
    g = torch.Generator().manual_seed(42)
    n = 5000
    poses = trajectory(n, g, step_deg=2.0, step_m=0.03)
    pairs = window_pairs(n, 4)
    rel = noisy_relative(poses, pairs, 0.3, 0.003, g)
    conf = torch.ones(len(pairs), dtype=torch.float64)
    ours = synchronize_sparse(n, pairs, rel, conf)
    assert ours.shape == (n, 4, 4) and torch.isfinite(ours).all()
    chain = synchronize_chain(n, pairs, rel)
    ours_rot, ours_trans = pose_errors(ours, poses)
    chain_rot, chain_trans = pose_errors(chain, poses)
    assert ours_rot.mean() < 0.8 * chain_rot.mean()
    assert ours_trans.mean() < 0.8 * chain_trans.mean()


def test_sparse_rejects_bad_input():
    pairs = torch.tensor([[0, 1], [2, 3]])
    rel = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
    with pytest.raises(SynchronizationError, match="disconnected"):
        synchronize_sparse(4, pairs, rel, torch.ones(2))
    with pytest.raises(SynchronizationError, match="self-pair"):
        synchronize_sparse(4, torch.tensor([[0, 0], [0, 1]]), rel, torch.ones(2))
    with pytest.raises(SynchronizationError, match="transforms"):
        synchronize_sparse(4, pairs, rel[:1], torch.ones(2))


def test_block_banded_cholesky_reports_indefinite_systems():
    band = torch.zeros(4, 2, 1, 1, dtype=torch.float64)
    band[:, 0] = 1.0
    band[2, 0] = -1.0
    with pytest.raises(SynchronizationError, match="not positive definite .*block row 2"):
        block_banded_cholesky(band)
