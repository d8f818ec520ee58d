"""Clip sampling: N views at a spacing within the range, never in the held-aside tail, seeded; the loader
resizes, scales the intrinsics and reads no ground truth."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stages.train import ClipLoader, ClipSampler
from stages.train.clips import CLIP_COLUMNS


def test_sampler_respects_views_spacing_and_holdout() -> None:
    sampler = ClipSampler({"a": 100, "b": 40}, views=5, spacing=(2, 6), holdout_fraction=0.2)
    assert sampler.holdout == {"a": (80, 100)}  # b: its 8-frame tail cannot hold a 9-frame clip
    rng = np.random.default_rng(0)
    seen_spacings = set()
    for _ in range(500):
        clip = sampler.sample(rng)
        idx = np.array(clip.indices)
        gaps = set(np.diff(idx).tolist())
        assert len(idx) == 5 and len(gaps) == 1  # one spacing per clip
        seen_spacings |= gaps
        assert 2 <= min(gaps) and max(gaps) <= 6
        start, _ = sampler.holdout.get(clip.sequence, (sampler.lengths[clip.sequence], None))
        assert idx[0] >= 0 and idx[-1] < start  # never a held-aside frame
    assert seen_spacings == {2, 3, 4, 5, 6}
    # Same seed, same clips; held-aside clips lie in the tails.
    again = [ClipSampler({"a": 100, "b": 40}, 5, (2, 6), 0.2).sample(np.random.default_rng(3)) for _ in range(3)]
    assert again == [ClipSampler({"a": 100, "b": 40}, 5, (2, 6), 0.2).sample(np.random.default_rng(3)) for _ in range(3)]
    held = sampler.heldout_clips(6, seed=1)
    assert len(held) == 6 and held == sampler.heldout_clips(6, seed=1)
    for clip in held:
        lo, hi = sampler.holdout[clip.sequence]
        assert lo <= clip.indices[0] and clip.indices[-1] < hi


def test_sampler_refuses_sequences_too_short_for_a_clip() -> None:
    with pytest.raises(ValueError, match="5 views 3 frame"):
        ClipSampler({"short": 10}, views=5, spacing=(3, 4))
    # A short tail is not held aside rather than making the sequence unusable.
    sampler = ClipSampler({"s": 12}, views=3, spacing=(1, 1), holdout_fraction=0.1)
    assert sampler.holdout == {} and sampler.train_frames == {"s": 12}


def test_loader_resizes_and_scales_intrinsics(tiny_tables) -> None:
    assert "gt_world_from_cam" not in CLIP_COLUMNS
    loader = ClipLoader(tiny_tables, (48, 64))
    assert loader.lengths() == {"tiny_a": 8, "tiny_b": 8}
    sampler = ClipSampler(loader.lengths(), views=3, spacing=(1, 2))
    clip = loader.load(sampler.sample(np.random.default_rng(0)))
    assert clip.images.shape == (3, 3, 48, 64) and clip.depth.shape == (3, 48, 64)
    assert clip.images.dtype == torch.float32 and 0.0 <= float(clip.images.min()) <= float(clip.images.max()) <= 1.0
    row = tiny_tables[0].slice(0, 1).to_pylist()[0]
    sx = 64 / row["width"]
    k = clip.intrinsics[0]
    assert k[0, 0] == pytest.approx(row["fx"] * sx, rel=1e-6)
    assert k[0, 2] == pytest.approx((row["cx"] + 0.5) * sx - 0.5, rel=1e-6)
    assert float((clip.depth > 0).float().mean()) > 0.5
