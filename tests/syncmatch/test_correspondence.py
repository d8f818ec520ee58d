import torch
import torch.nn.functional as F

from syncmatch.correspondence import MatchConfig, knn_top2, match_pairs, ratio_matches


def _feats(generator, count, dim=16):
    return F.normalize(torch.randn(count, dim, generator=generator), dim=-1)


def test_knn_top2_matches_brute_force_across_chunks():
    g = torch.Generator().manual_seed(21)
    q, r = _feats(g, 300), _feats(g, 257)
    xq, xr = torch.randn(300, 3, generator=g), torch.randn(257, 3, generator=g)
    valid = torch.rand(257, generator=g) > 0.2
    for lam in (0.0, 2.0):
        idx = knn_top2(q, r, valid, xq, xr, spatial_weight=lam, chunk_size=64)
        dist = 1 - q @ r.t() + lam * torch.cdist(xq, xr)
        dist[:, ~valid] = float("inf")
        assert torch.equal(idx, dist.topk(2, dim=1, largest=False).indices)


def test_ratio_matches_finds_true_pairs_and_excludes_invalid():
    g = torch.Generator().manual_seed(22)
    base = _feats(g, 200)
    perm = torch.randperm(200, generator=g)
    fi = base
    fj = F.normalize(base[perm] + 0.05 * torch.randn(200, 16, generator=g), dim=-1)  # fj[k] ~ fi[perm[k]]
    valid_i = torch.ones(200, dtype=torch.bool)
    valid_i[:20] = False
    valid_j = torch.ones(200, dtype=torch.bool)
    idx_i, idx_j, w = ratio_matches(fi, fj, valid_i, valid_j, config=MatchConfig(top_k=100))
    assert idx_i.shape == (100,) and w.shape == (100,)
    assert (idx_i >= 20).all()  # invalid-depth points never matched
    assert torch.equal(perm[idx_j], idx_i)  # all kept matches are right
    assert (w[:-1] >= w[1:]).all() and (w > 0).all() and (w <= 1).all()


def test_ratio_weights_are_differentiable_and_padding_is_zero():
    g = torch.Generator().manual_seed(23)
    fi = _feats(g, 30).requires_grad_(True)
    fj = _feats(g, 40)
    idx_i, idx_j, w = ratio_matches(fi, fj, torch.ones(30, dtype=torch.bool), torch.ones(40, dtype=torch.bool),
                                    config=MatchConfig(top_k=50))
    assert (w[30:] == 0).all()  # 30 queries -> 20 padded slots
    w.sum().backward()
    assert fi.grad is not None and torch.isfinite(fi.grad).all() and fi.grad.abs().sum() > 0


def test_mutual_and_bidirectional_options():
    g = torch.Generator().manual_seed(24)
    fi, fj = _feats(g, 150), _feats(g, 150)
    ones = torch.ones(150, dtype=torch.bool)
    a, b, w = ratio_matches(fi, fj, ones, ones, config=MatchConfig(top_k=150, mutual=True))
    kept = a[w > 0]
    back = knn_top2(fj[b[w > 0]], fi)[:, 0]
    assert torch.equal(back, kept)  # every kept match is a mutual nearest neighbour
    a2, b2, w2 = ratio_matches(fi, fj, ones, ones, config=MatchConfig(top_k=300, bidirectional=True))
    assert int((w2 > 0).sum()) > 150  # both directions contribute
    corr = match_pairs(torch.stack([fi, fj, fi]), torch.stack([ones, ones, ones]), torch.tensor([[0, 1], [0, 2]]),
                       config=MatchConfig(top_k=20))
    assert corr.idx_i.shape == (2, 20)
    assert torch.equal(corr.idx_i[1], corr.idx_j[1])  # view 2 is a copy of view 0
