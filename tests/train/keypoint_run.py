"""Seeded synthetic positives for the descriptor-training tests, and a runner a subprocess can be killed in.

The "descriptors" are RootSIFT-like non-negative unit vectors; a positive pair is a vector and a distorted
copy of it (a fixed random linear distortion plus noise), so a model can learn to undo the distortion.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from stages.train.keypoint_descriptor import KeypointFinetuneConfig, train_descriptor
from stages.train.keypoint_pairs import Positives


def synthetic_positives(seed: int = 0, frame_pairs: int = 12, per_pair: int = 64, dim: int = 128
                        ) -> tuple[np.ndarray, Positives, Positives]:
    """-> (descriptors [K x D] float16, training positives, held-out positives)."""
    rng = np.random.default_rng(seed)
    distortion = np.eye(dim) + 0.6 * rng.standard_normal((dim, dim)) / np.sqrt(dim)
    n = frame_pairs * per_pair
    clean = np.abs(rng.standard_normal((2 * n, dim)))
    seen = np.abs(clean @ distortion + 0.15 * rng.standard_normal((2 * n, dim)))
    descriptors = np.concatenate([clean, seen])
    descriptors /= np.linalg.norm(descriptors, axis=1, keepdims=True)
    world = rng.uniform(-2, 2, (2 * n, 3)).astype(np.float32)

    def part(rows: np.ndarray) -> Positives:
        pair = (np.arange(len(rows)) // per_pair).astype(np.int32)
        return Positives(rows, rows + 2 * n, pair, world[rows], np.zeros((pair.max() + 1, 2), np.int64))

    return descriptors.astype(np.float16), part(np.arange(n)), part(np.arange(n, 2 * n))


def small_config(**overrides) -> KeypointFinetuneConfig:
    base = dict(steps=12, batch=64, pairs_per_batch=2, hidden=32, lr=3e-3, checkpoint_every=4, threads=1)
    base.update(overrides)
    return KeypointFinetuneConfig(**base)


def run(out_dir: Path, steps: int) -> None:
    descriptors, positives, _ = synthetic_positives()
    train_descriptor(descriptors, positives, out_dir, small_config(steps=steps), seed=3, budget_s=1e9,
                     run_fingerprint="test")


if __name__ == "__main__":
    run(Path(sys.argv[1]), int(sys.argv[2]))
