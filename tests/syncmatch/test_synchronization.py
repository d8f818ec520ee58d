import logging

import pytest
import torch

from syncmatch.geometry import pose_errors, relative_transforms
from syncmatch.sparse_sync import synchronize_sparse
from syncmatch.synchronization import (
    SyncConfig,
    SynchronizationError,
    synchronize,
    synchronize_chain,
    synchronize_eig,
)

from .helpers import noisy_relative, random_poses, trajectory, window_pairs


def _ones(pairs):
    return torch.ones(len(pairs), dtype=torch.float64)


def _dense(n, pairs, rel, conf, **kw):
    return synchronize(n, pairs, rel, conf, SyncConfig(**kw)).world_from_cam


@pytest.mark.parametrize("method", ["dense", "eig", "sparse", "chain"])
def test_all_methods_exact_on_consistent_input(method):
    g = torch.Generator().manual_seed(30)
    poses = random_poses(7, g)
    pairs = window_pairs(7, 7)
    rel = relative_transforms(poses, pairs)
    conf = torch.rand(len(pairs), generator=g, dtype=torch.float64) + 0.1
    out = {
        "dense": lambda: _dense(7, pairs, rel, conf),
        "eig": lambda: synchronize_eig(7, pairs, rel, conf),
        "sparse": lambda: synchronize_sparse(7, pairs, rel, conf),
        "chain": lambda: synchronize_chain(7, pairs, rel),
    }[method]()
    assert torch.allclose(out[0], torch.eye(4, dtype=torch.float64), atol=1e-12)
    rot, trans = pose_errors(out, poses)
    assert rot.max() < 1e-4 and trans.max() < 1e-9


def test_pairs_in_either_order_give_the_same_result():
    g = torch.Generator().manual_seed(31)
    poses = random_poses(5, g)
    pairs = window_pairs(5, 5)
    rel = noisy_relative(poses, pairs, 2.0, 0.05, g)
    conf = _ones(pairs)
    flipped = synchronize(5, pairs.flip(1), torch.linalg.inv(rel), conf).world_from_cam
    assert torch.allclose(flipped, _dense(5, pairs, rel, conf), atol=1e-9)


@pytest.mark.parametrize("num_views", [6, 10])
@pytest.mark.parametrize("rot_deg,trans_m", [(3.0, 0.0), (0.0, 0.1), (3.0, 0.1)])
def test_noisy_all_pairs_beats_chaining_and_matches_eig(num_views, rot_deg, trans_m):
    g = torch.Generator().manual_seed(32 + num_views)
    poses = random_poses(num_views, g)
    pairs = window_pairs(num_views, num_views)
    rel = noisy_relative(poses, pairs, rot_deg, trans_m, g)
    conf = _ones(pairs)
    ours = _dense(num_views, pairs, rel, conf)
    eig = synchronize_eig(num_views, pairs, rel, conf)
    chain = synchronize_chain(num_views, pairs, rel)
    ours_rot, ours_trans = pose_errors(ours, poses)
    chain_rot, chain_trans = pose_errors(chain, poses)
    if rot_deg:
        assert ours_rot.mean() < 0.5 * chain_rot.mean()
    if trans_m:
        assert ours_trans.mean() < 0.75 * chain_trans.mean()
    diff_rot, diff_trans = pose_errors(ours, eig)
    assert diff_rot.max() < 0.1  # degrees, against 3 degree noise
    assert diff_trans.max() < 0.1 * max(trans_m, 0.05) + 0.002


def test_confidence_weights_down_weight_bad_pairs():
    g = torch.Generator().manual_seed(33)
    poses = random_poses(6, g)
    pairs = window_pairs(6, 6)
    rel = noisy_relative(poses, pairs, 0.5, 0.01, g)
    bad = torch.tensor([2, 7, 11])
    rel[bad] = noisy_relative(poses, pairs[bad], 40.0, 1.0, g)
    uniform = pose_errors(_dense(6, pairs, rel, _ones(pairs)), poses)
    conf = _ones(pairs)
    conf[bad] = 0.01
    weighted = pose_errors(_dense(6, pairs, rel, conf), poses)
    assert weighted[0].mean() < 0.3 * uniform[0].mean()
    assert weighted[1].mean() < 0.3 * uniform[1].mean()


def test_disconnected_graph_is_an_explicit_error():
    g = torch.Generator().manual_seed(34)
    poses = random_poses(6, g)
    pairs = torch.tensor([[0, 1], [1, 2], [3, 4], [4, 5], [2, 3]])
    rel = relative_transforms(poses, pairs)
    conf = torch.tensor([1.0, 1.0, 1.0, 1.0, 0.0], dtype=torch.float64)  # the bridge has zero confidence
    for run in (
        lambda: synchronize(6, pairs, rel, conf),
        lambda: synchronize_sparse(6, pairs, rel, conf),
        lambda: synchronize_eig(6, pairs, rel, conf),
    ):
        with pytest.raises(SynchronizationError, match=r"disconnected: 3 of 6 views .*views 3, 4, 5"):
            run()
    with pytest.raises(SynchronizationError, match=r"\(2, 3\) is missing"):
        synchronize_chain(6, pairs[:4], rel[:4])


def test_400_view_chain_does_not_collapse(caplog):
    g = torch.Generator().manual_seed(35)
    n = 400
    poses = trajectory(n, g)
    pairs = window_pairs(n, 2)  # adjacent only: the hardest case for mass spreading
    rel = noisy_relative(poses, pairs, 0.2, 0.002, g)
    conf = _ones(pairs)
    # The pitfall: 10 squarings (2^10 > N) leave far views with (almost) no mass.
    with caplog.at_level(logging.WARNING, logger="syncpose.syncmatch"):
        fixed = synchronize(n, pairs, rel, conf, SyncConfig(num_squarings=10))
    assert int((fixed.masses < 1e-9).sum()) > 100
    assert "limit mass" in caplog.text and "unreliable" in caplog.text
    auto = synchronize(n, pairs, rel, conf)
    assert auto.num_squarings > 10
    assert float(auto.masses.min()) >= 0.5 / (2 * (n - 1))  # limit mass c_0 / sum_k c_k = 1 / (2 (N - 1))
    chain = synchronize_chain(n, pairs, rel)  # a tree: chaining is the exact answer
    rot, trans = pose_errors(auto.world_from_cam, chain)
    assert rot.max() < 1e-3 and trans.max() < 1e-6
    assert torch.isfinite(auto.world_from_cam).all()


def test_gradients_finite_through_squaring_but_not_through_eigh():
    g = torch.Generator().manual_seed(36)
    poses = random_poses(6, g)
    pairs = window_pairs(6, 6)
    rel = relative_transforms(poses, pairs).requires_grad_(True)  # consistent: top eigenvalues coincide
    conf = (torch.rand(len(pairs), generator=g, dtype=torch.float64) + 0.5).requires_grad_(True)
    target = torch.randn(6, 4, 4, generator=g, dtype=torch.float64)

    (_dense(6, pairs, rel, conf) * target).sum().backward()
    assert torch.isfinite(rel.grad).all() and torch.isfinite(conf.grad).all()
    assert rel.grad.abs().sum() > 0 and rel.grad.abs().max() < 1e3

    rel.grad = None
    (synchronize_eig(6, pairs, rel, conf) * target).sum().backward()
    assert not torch.isfinite(rel.grad).all()  # eigh backward divides by lambda_i - lambda_j = 0
