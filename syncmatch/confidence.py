"""Pairwise confidence: mean correspondence weight, thresholded for non-adjacent pairs."""

from __future__ import annotations

import torch


def mean_confidence(weights: torch.Tensor) -> torch.Tensor:
    """Mean correspondence weight per pair (over the K top-k slots; zero padding counts as 0).

    weights: [P x K] -> [P]
    """
    return weights.mean(dim=-1)


def threshold_confidence(confidence: torch.Tensor, pairs: torch.Tensor, threshold: float = 0.4) -> torch.Tensor:
    """c <- max(0, c - g) / (1 - g) for pairs with |i - j| > 1; adjacent pairs keep their value.

    Sparing adjacent pairs keeps the chain connected, so synchronization is always possible.

    confidence: [P], pairs: [P x 2] (long) -> [P]
    """
    if not 0.0 <= threshold < 1.0:
        raise ValueError(f"confidence threshold must be in [0, 1), got {threshold}")
    rescaled = (confidence - threshold).clamp_min(0.0) / (1.0 - threshold)
    adjacent = (pairs[:, 0] - pairs[:, 1]).abs() <= 1
    return torch.where(adjacent, confidence, rescaled)
