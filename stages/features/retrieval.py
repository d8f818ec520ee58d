"""Retrieval descriptors: a per-sequence visual vocabulary and one TF-IDF word histogram per frame."""

from __future__ import annotations

import numpy as np
import torch


def build_vocabulary(descriptors: np.ndarray, words: int, seed: int, sample: int = 20000, iterations: int = 8) -> np.ndarray:
    """k-means (cosine) on a seeded sample of descriptors [K x D] -> unit-norm centres [W x D]."""
    rng = np.random.default_rng(seed)
    n = len(descriptors)
    if n == 0:
        return np.zeros((0, descriptors.shape[1]), dtype=np.float32)
    pick = np.sort(rng.choice(n, size=min(sample, n), replace=False))
    data = torch.from_numpy(np.asarray(descriptors[pick], dtype=np.float32))
    data = torch.nn.functional.normalize(data, dim=1)
    words = min(words, len(data))
    centres = data[torch.from_numpy(rng.choice(len(data), size=words, replace=False))].clone()
    for _ in range(iterations):
        assign = (data @ centres.T).argmax(dim=1)
        sums = torch.zeros_like(centres).index_add_(0, assign, data)
        counts = torch.bincount(assign, minlength=words)
        moved = counts > 0
        centres[moved] = torch.nn.functional.normalize(sums[moved], dim=1)
    return centres.numpy()


def word_histograms(descriptors: np.ndarray, offsets: np.ndarray, counts: np.ndarray, vocabulary: np.ndarray) -> np.ndarray:
    """Per-frame TF-IDF histograms of visual words, L2-normalised.

    descriptors: [K x D] rows of all frames (a memmap is read frame by frame), offsets/counts: [N]
    -> [N x W] float32
    """
    n, words = len(offsets), len(vocabulary)
    hist = np.zeros((n, max(words, 1)), dtype=np.float64)
    if words == 0:
        return hist.astype(np.float32)
    vocab = torch.from_numpy(vocabulary)
    for f, (start, count) in enumerate(zip(offsets, counts)):
        desc = descriptors[int(start): int(start) + int(count)]
        if len(desc):
            assign = (torch.from_numpy(np.asarray(desc, dtype=np.float32)) @ vocab.T).argmax(dim=1).numpy()
            hist[f] = np.bincount(assign, minlength=words)
    df = (hist > 0).sum(axis=0)
    idf = np.log((n + 1.0) / (df + 1.0))
    tfidf = hist / np.maximum(hist.sum(axis=1, keepdims=True), 1.0) * idf
    norm = np.linalg.norm(tfidf, axis=1, keepdims=True)
    return (tfidf / np.maximum(norm, 1e-12)).astype(np.float32)
