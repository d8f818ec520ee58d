"""Tiny rendered RGB-D sequences for the training tests (2 sequences, 8 frames of 80x64)."""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pytest

from stages.ingest import IngestConfig, SequenceRef, ingest_sequence
from stages.synth import family_config, write_sequence
from stages.train import TrainConfig

NAMES = ("tiny_a", "tiny_b")
REPO_ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("train_synth")
    for k, name in enumerate(NAMES):
        write_sequence(root / name, family_config("easy", num_frames=8, width=80, height=64), seed=31 + k)
    return root


@pytest.fixture(scope="session")
def tiny_tables(tiny_root: Path) -> list[pa.Table]:
    return [ingest_sequence(SequenceRef(n, tiny_root / n, "train"), "folder", IngestConfig()).frames for n in NAMES]


def tiny_config(**overrides) -> TrainConfig:
    """A run of a few steps at 48x64, 3 views: seconds on 2 cores."""
    base = dict(steps=3, resolution=(48, 64), views=3, spacing=(1, 2), batch=1, checkpoint_every=2, eval_every=2,
                eval_clips=1, holdout_fraction=0.4, threads=1, seed=5, cache_frames=0)
    base.update(overrides)
    return TrainConfig(**base)
