"""Candidate pairs of a sequence: a time window, all pairs for short sequences, and retrieval loops."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class CandidateConfig:
    """window: pairs with |i - j| < window; all_pairs_max: sequences with at most this many frames match
    every pair (sparse keyframes have wide baselines and no useful time order); retrieval_per_frame: loop
    candidates per frame among frames at least ``retrieval_min_gap`` apart whose retrieval descriptors
    have cosine similarity >= ``retrieval_min_similarity``."""

    window: int = 4
    all_pairs_max: int = 100
    retrieval_per_frame: int = 2
    retrieval_min_gap: int = 30
    retrieval_min_similarity: float = 0.3
    retrieval_block: int = 1024


def window_pairs(num_frames: int, window: int) -> np.ndarray:
    """Every (i, j) with 0 < j - i < window. -> [P x 2] int64"""
    if num_frames < 2:
        return np.zeros((0, 2), np.int64)
    i, d = np.meshgrid(np.arange(num_frames), np.arange(1, max(window, 2)), indexing="ij")
    j = i + d
    keep = j < num_frames
    return np.stack([i[keep], j[keep]], axis=1).astype(np.int64)


def all_pairs(num_frames: int) -> np.ndarray:
    """Every (i, j), i < j. -> [P x 2] int64"""
    i, j = np.triu_indices(num_frames, k=1)
    return np.stack([i, j], axis=1).astype(np.int64)


def retrieval_pairs(global_descriptors: np.ndarray, config: CandidateConfig, usable: np.ndarray | None = None) -> np.ndarray:
    """Top retrieval neighbours per frame, far apart in time; each frame proposes at most
    ``retrieval_per_frame``. The similarity is computed in row blocks, so memory is O(block x N).

    global_descriptors: [N x G] L2-normalised, usable: [N] bool -> [P x 2] int64 (i < j, unique)
    """
    n = len(global_descriptors)
    r = config.retrieval_per_frame
    if n < 2 or r <= 0:
        return np.zeros((0, 2), np.int64)
    g = np.asarray(global_descriptors, dtype=np.float32)
    usable = np.ones(n, bool) if usable is None else usable
    found = []
    idx = np.arange(n)
    for start in range(0, n, config.retrieval_block):
        rows = idx[start: start + config.retrieval_block]
        sim = g[rows] @ g.T
        sim[np.abs(rows[:, None] - idx[None, :]) < config.retrieval_min_gap] = -np.inf
        sim[:, ~usable] = -np.inf
        sim[~usable[rows]] = -np.inf
        k = min(r, n)
        top = np.argpartition(-sim, k - 1, axis=1)[:, :k]
        for row, cols in zip(rows, top):
            for col in cols:
                if sim[row - start, col] >= config.retrieval_min_similarity:
                    found.append((min(row, col), max(row, col)))
    if not found:
        return np.zeros((0, 2), np.int64)
    return np.unique(np.array(found, dtype=np.int64), axis=0)


def candidate_pairs(num_frames: int, global_descriptors: np.ndarray, config: CandidateConfig,
                    usable: np.ndarray | None = None) -> tuple[np.ndarray, list[str]]:
    """All candidates with their kind ("all", "window", "retrieval"). -> ([P x 2], kinds [P])"""
    if num_frames <= config.all_pairs_max:
        pairs = all_pairs(num_frames)
        return pairs, ["all"] * len(pairs)
    window = window_pairs(num_frames, config.window)
    loops = retrieval_pairs(global_descriptors, config, usable)
    if len(loops):
        known = {tuple(p) for p in window.tolist()}
        loops = np.array([p for p in loops.tolist() if tuple(p) not in known], dtype=np.int64).reshape(-1, 2)
    pairs = np.concatenate([window, loops]) if len(loops) else window
    return pairs, ["window"] * len(window) + ["retrieval"] * len(loops)
