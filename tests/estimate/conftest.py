"""Small rendered RGB-D sequences with exact ground truth, shared by the estimator tests."""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pytest

from stages.ingest import IngestConfig, SequenceRef, ingest_sequence
from stages.synth import family_config, write_sequence


def render(root: Path, name: str, family: str, frames: int, seed: int, width: int = 320, height: int = 240,
           **overrides) -> Path:
    return write_sequence(root / name, family_config(family, num_frames=frames, width=width, height=height, **overrides),
                          seed)


def ingest(folder: Path) -> pa.Table:
    return ingest_sequence(SequenceRef(folder.name, folder, "train"), "folder", IngestConfig()).frames


@pytest.fixture(scope="session")
def easy_sequence(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """16 frames of the easy family at 320x240 (seed 11)."""
    return render(tmp_path_factory.mktemp("synth"), "easy", "easy", 16, seed=11)


@pytest.fixture(scope="session")
def easy_frames(easy_sequence: Path) -> pa.Table:
    return ingest(easy_sequence)
