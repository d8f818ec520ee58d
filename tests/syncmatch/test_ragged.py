import pytest
import torch
import torch.nn.functional as F

from syncmatch.ragged import RaggedMatchConfig, match_ragged


def _unit(x: torch.Tensor) -> torch.Tensor:
    return F.normalize(x, dim=-1)


def _reference(da, db, xa=None, xb=None, config=RaggedMatchConfig()):
    """Brute-force matches of one pair as a set of (i, j, weight)."""
    if da.shape[0] < 2 or db.shape[0] < 2:
        return {}
    dist = 1.0 - da.float() @ db.float().t()
    if config.spatial_weight:
        dist = dist + config.spatial_weight * torch.cdist(xa.double(), xb.double()).float()
    top = dist.topk(2, dim=1, largest=False)
    out = {}
    for i in range(da.shape[0]):
        d1, d2 = float(top.values[i, 0].clamp_min(0)), float(top.values[i, 1].clamp_min(0))
        j = int(top.indices[i, 0])
        ratio = d1 / d2 if d2 > 1e-12 else 1.0
        if ratio >= config.ratio or (config.mutual and int(dist[:, j].argmin()) != i):
            continue
        out[i] = (j, 1.0 - ratio)
    return out


def _as_dict(m, p):
    n = int(m.counts[p])
    return {int(i): (int(j), float(w)) for i, j, w in zip(m.idx_a[p, :n], m.idx_b[p, :n], m.weights[p, :n])}


def test_recovers_a_permutation_of_noisy_descriptors():
    g = torch.Generator().manual_seed(0)
    da = _unit(torch.randn(300, 128, generator=g))
    perm = torch.randperm(300, generator=g)
    db = _unit(da[perm] + 0.05 * torch.randn(300, 128, generator=g))  # db[k] ~ da[perm[k]]
    db = torch.cat([db, _unit(torch.randn(50, 128, generator=g))])  # distractors
    m = match_ragged([da], [db])
    assert int(m.counts[0]) == 300 and m.idx_a.shape == (1, 300)
    expected = torch.empty(300, dtype=torch.long)
    expected[perm] = torch.arange(300)
    assert torch.equal(m.idx_b[0], expected[m.idx_a[0]])
    assert torch.equal(m.idx_a[0].sort().values, torch.arange(300))
    assert (m.weights[0] > 0.5).all() and (m.weights[0][:-1] >= m.weights[0][1:]).all()  # best first


def test_ratio_test_removes_ambiguous_duplicates():
    g = torch.Generator().manual_seed(1)
    da = _unit(torch.randn(100, 64, generator=g))
    db = _unit(da + 0.02 * torch.randn(100, 64, generator=g))
    ambiguous = torch.arange(0, 100, 5)
    # Near-copies of some of b's descriptors (repeated texture): d1 ~ d2 for their matches.
    twins = _unit(db[ambiguous] + 0.002 * torch.randn(len(ambiguous), 64, generator=g))
    m = match_ragged([da], [torch.cat([db, twins])], config=RaggedMatchConfig(mutual=False))
    kept = set(m.idx_a[0, : int(m.counts[0])].tolist())
    assert kept == set(range(100)) - set(ambiguous.tolist())
    # Exact duplicates: d1 = d2 = 0 counts as ambiguous, not as a perfect match.
    exact = match_ragged([da], [torch.cat([da, da[:3]])], config=RaggedMatchConfig(mutual=False))
    assert set(exact.idx_a[0, : int(exact.counts[0])].tolist()) == set(range(3, 100))


def test_spatial_term_picks_the_geometrically_right_twin():
    g = torch.Generator().manual_seed(2)
    n = 40
    da = _unit(torch.randn(n, 32, generator=g))
    offset = torch.tensor([1000.0, -2000.0, 500.0], dtype=torch.float64)  # world coordinates far from 0
    xa = torch.rand(n, 3, generator=g, dtype=torch.float64) * 4.0 + offset
    # b: the same points slightly moved, plus a descriptor twin of point 7 one metre away.
    db = torch.cat([da, da[7:8]])
    xb = torch.cat([xa + 0.01, xa[7:8] + torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)])
    plain = match_ragged([da], [db])
    assert 7 not in plain.idx_a[0, : int(plain.counts[0])].tolist()  # identical twins: ambiguous
    m = match_ragged([da], [db], [xa], [xb], RaggedMatchConfig(spatial_weight=10.0))
    got = _as_dict(m, 0)
    assert got[7][0] == 7 and got[7][1] > 0.5
    assert all(j == i for i, (j, _) in got.items()) and len(got) == n
    # Moving the whole scene does not change anything (coordinates are centred per pair).
    moved = match_ragged([da], [db], [xa - offset], [xb - offset], RaggedMatchConfig(spatial_weight=10.0))
    assert got == _as_dict(moved, 0)


def test_ragged_sizes_and_empty_sides_match_the_brute_force_reference():
    g = torch.Generator().manual_seed(3)
    sizes = [(5, 300), (300, 7), (0, 10), (10, 0), (1, 50), (50, 1), (2, 2), (120, 90)]
    da, db = [], []
    for ka, kb in sizes:
        base = _unit(torch.randn(max(ka, kb), 16, generator=g))
        da.append(_unit(base[:ka] + 0.1 * torch.randn(ka, 16, generator=g)))
        db.append(_unit(base[torch.randperm(max(ka, kb), generator=g)[:kb]] + 0.1 * torch.randn(kb, 16, generator=g)))
    m = match_ragged(da, db)
    assert m.counts.shape == (len(sizes),) and m.idx_a.shape[1] == int(m.counts.max())
    for p in range(len(sizes)):
        ref = _reference(da[p], db[p])
        got = _as_dict(m, p)
        assert got.keys() == ref.keys()
        for i in ref:
            assert got[i][0] == ref[i][0] and got[i][1] == pytest.approx(ref[i][1], abs=1e-5)
    assert m.counts[2:6].tolist() == [0, 0, 0, 0]
    assert (m.weights[~m.valid] == 0).all() and (m.idx_a[~m.valid] == 0).all()
    # All sides empty still gives K = 1.
    empty = match_ragged([torch.zeros(0, 16)], [torch.zeros(3, 16)])
    assert empty.idx_a.shape == (1, 1) and int(empty.counts[0]) == 0


def test_chunking_and_float16_give_the_same_result_as_one_batch():
    g = torch.Generator().manual_seed(4)
    da, db, xa, xb = [], [], [], []
    for _ in range(6):
        ka, kb = int(torch.randint(20, 200, (1,), generator=g)), int(torch.randint(20, 200, (1,), generator=g))
        base = _unit(torch.randn(250, 24, generator=g))
        da.append(_unit(base[:ka] + 0.2 * torch.randn(ka, 24, generator=g)))
        db.append(_unit(base[50:50 + kb] + 0.2 * torch.randn(kb, 24, generator=g)))
        xa.append(torch.rand(ka, 3, generator=g, dtype=torch.float64))
        xb.append(torch.rand(kb, 3, generator=g, dtype=torch.float64))
    for spatial in (0.0, 2.0):
        one = match_ragged(da, db, xa, xb, RaggedMatchConfig(spatial_weight=spatial, top_k=60))
        # 3,000 elements per chunk: every pair alone and in row slices of a few rows.
        tiny = RaggedMatchConfig(spatial_weight=spatial, top_k=60, max_batch_elements=3000)
        small = match_ragged(da, db, xa, xb, tiny)
        assert torch.equal(one.counts, small.counts) and torch.equal(one.idx_a, small.idx_a)
        assert torch.equal(one.idx_b, small.idx_b) and torch.allclose(one.weights, small.weights, atol=1e-6)
        assert int(one.counts.max()) <= 60 and int(one.counts.min()) > 0
    half = match_ragged([d.half() for d in da], [d.half() for d in db], config=RaggedMatchConfig(top_k=60))
    assert half.weights.dtype == torch.float32 and half.counts.sum() > 0


def test_gather_and_input_errors():
    g = torch.Generator().manual_seed(5)
    da = _unit(torch.randn(30, 8, generator=g))
    xa = torch.randn(30, 3, generator=g)
    m = match_ragged([da, da[:1]], [da, da])
    pa, pb = m.gather([xa, xa[:1]], [xa, xa])
    assert pa.shape == (2, int(m.counts.max()), 3)
    assert torch.equal(pa[0, : int(m.counts[0])], pb[0, : int(m.counts[0])])  # self-matching: same points
    assert (pa[1] == 0).all()
    with pytest.raises(ValueError, match="needs xyz_a"):
        match_ragged([da], [da], config=RaggedMatchConfig(spatial_weight=1.0))
    with pytest.raises(ValueError, match="descriptor sets"):
        match_ragged([da], [])
    with pytest.raises(ValueError, match="must be"):
        match_ragged([da], [da[:, :4]])
