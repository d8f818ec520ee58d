"""Shared pytest fixtures: seeded randomness and the real TUM sample in ../shared/data."""

from __future__ import annotations

import os
import random
from pathlib import Path

import numpy as np
import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent
SHARED_DATA = Path(os.environ.get("SYNCPOSE_SHARED_DATA", REPO_ROOT.parent / "shared" / "data"))
TUM_SAMPLE = SHARED_DATA / "tum_fr1_rpy_head"


@pytest.fixture(autouse=True)
def _seed_everything() -> None:
    """Every test starts from the same seeds, so results do not depend on test order."""
    random.seed(0)
    np.random.seed(0)
    try:
        import torch

        torch.manual_seed(0)
    except ImportError:  # pragma: no cover - torch is a hard dependency
        pass


@pytest.fixture
def tum_sample() -> Path:
    """The first 150 frames of TUM fr1/rpy (real data); skips where ../shared/data is absent."""
    if not (TUM_SAMPLE / "rgb.txt").is_file():
        pytest.skip(f"real TUM sample not found at {TUM_SAMPLE} (set SYNCPOSE_SHARED_DATA to its parent)")
    return TUM_SAMPLE
