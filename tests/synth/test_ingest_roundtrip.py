"""The ETH3D reader (stages.ingest) ingests synthetic output like real data."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from manifests.matrices import column_to_matrices
from stages.synth import family_config, write_sequences
from stages.synth.writer import prepare_sequence

try:
    from stages.ingest import IngestConfig, discover_sequences, ingest_sequence
except ImportError as exc:  # the reader is written in parallel with this package
    pytest.skip(f"stages.ingest is not importable yet ({exc})", allow_module_level=True)


def test_eth3d_reader_ingests_synthetic_sequences(tmp_path: Path) -> None:
    config = dataclasses.replace(family_config("easy", num_frames=4, width=48, height=36), start_time_s=1000.0)
    paths = write_sequences(tmp_path, 2, config, seed=3)
    refs = discover_sequences("folder", tmp_path, None)
    assert [r.name for r in refs] == [p.name for p in paths]
    for ref, path in zip(refs, paths):
        seq = ingest_sequence(ref, "folder", IngestConfig())
        row = seq.sequence
        assert row["num_frames"] == 4 and row["status"] == "ok" and row["has_ground_truth"]
        assert (row["width"], row["height"]) == (48, 36)
        assert (row["fx"], row["fy"], row["cx"], row["cy"]) == pytest.approx(config.intrinsics)
        assert row["depth_scale"] == 5000.0
        frames = seq.frames
        assert frames.num_rows == 4
        assert np.allclose(frames.column("timestamp").to_numpy(), 1000.0 + np.arange(4) / 30.0, atol=1e-6)
        gt, valid = column_to_matrices(frames.column("gt_world_from_cam"))
        assert valid.all()
        seed = json.loads((path / "synth.json").read_text())["seed"]
        assert np.allclose(gt, prepare_sequence(config, seed).poses, atol=1e-7)
