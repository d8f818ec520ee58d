"""Short synthetic sequences for the baseline tests, rendered and ingested once per session.

12 frames of the ``easy`` family at 6 fps (about 18 cm and 20 degrees of motion: enough baseline for
structure from motion). 160x120 for Open3D; 320x240 for the feature-based methods, since at 160x120
SIFT finds ~130 features per image (COLMAP needs 100 inliers to initialise) and ORB-SLAM3 needs more
than 500 features with depth to start a map.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from manifests import write_manifest
from stages.ingest import IngestConfig, SequenceRef, ingest_sequence
from stages.synth import family_config, write_sequences

FRAMES = 12
FPS = 6.0


def _render(root: Path, width: int, height: int, seed: int) -> Path:
    """Render one sequence and write its ingested frames manifest; returns the manifest path."""
    folder = write_sequences(root / "data", 1, family_config("easy", num_frames=FRAMES, width=width, height=height,
                                                              fps=FPS), seed=seed)[0]
    ingested = ingest_sequence(SequenceRef(folder.name, folder, "train"), "folder", IngestConfig())
    return write_manifest("frames", ingested.frames, root / "frames.parquet", {"fingerprint": f"test-{width}"})


@pytest.fixture(scope="session")
def small_sequence(tmp_path_factory) -> Path:
    return _render(tmp_path_factory.mktemp("synth160"), 160, 120, seed=3)


@pytest.fixture(scope="session")
def medium_sequence(tmp_path_factory) -> Path:
    return _render(tmp_path_factory.mktemp("synth320"), 320, 240, seed=3)
