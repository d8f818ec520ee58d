"""Candidate pairs: the window, all pairs for short sequences, retrieval loops far apart in time."""

from __future__ import annotations

import numpy as np

from stages.match import CandidateConfig, all_pairs, candidate_pairs, retrieval_pairs, window_pairs


def test_window_and_all_pairs() -> None:
    assert window_pairs(5, 3).tolist() == [[0, 1], [0, 2], [1, 2], [1, 3], [2, 3], [2, 4], [3, 4]]
    assert len(all_pairs(60)) == 60 * 59 // 2
    assert window_pairs(1, 4).shape == (0, 2)


def test_short_sequences_match_every_pair_long_ones_a_window_plus_loops() -> None:
    rng = np.random.default_rng(0)
    g = rng.normal(size=(300, 16))
    g[250] = g[10] + 0.01 * rng.normal(size=16)  # a revisit
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    pairs, kinds = candidate_pairs(80, g[:80], CandidateConfig())
    assert set(kinds) == {"all"} and len(pairs) == 80 * 79 // 2
    conf = CandidateConfig(window=3, retrieval_per_frame=1, retrieval_min_similarity=0.9)
    pairs, kinds = candidate_pairs(300, g, conf)
    loops = {tuple(p) for p, k in zip(pairs.tolist(), kinds) if k == "retrieval"}
    assert loops == {(10, 250)}
    assert sum(k == "window" for k in kinds) == 2 * 300 - 3


def test_retrieval_is_bounded_per_frame_and_skips_unusable_frames() -> None:
    g = np.ones((200, 8)) / np.sqrt(8)  # every frame looks the same
    conf = CandidateConfig(retrieval_per_frame=2, retrieval_min_gap=30, retrieval_block=64)
    pairs = retrieval_pairs(g, conf)
    assert len(pairs) <= 2 * 200 and (np.abs(pairs[:, 1] - pairs[:, 0]) >= 30).all()
    usable = np.ones(200, bool)
    usable[:100] = False
    assert (retrieval_pairs(g, conf, usable) >= 100).all()
