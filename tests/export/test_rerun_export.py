"""`export --format rerun`: an .rrd per sequence that rerun-sdk reads back with the camera path, the
pinhole camera and its images on the frame timeline, and the fused points."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.pipeline.helpers import cli
from tests.report.run_factory import LABEL, build_run

rr = pytest.importorskip("rerun", reason="rerun-sdk is an optional extra: pip install 'syncpose[rerun]'")


def test_rerun_recording_reads_back(tmp_path: Path) -> None:
    from rerun.chunk import RrdReader

    run, names = build_run(tmp_path, count=1, evaluate=False)
    code, out = cli("export", "--run-dir", run, "--format", "rerun")
    assert code == 0, out
    path = run / "exports" / LABEL / "rerun" / f"{names[0]}.rrd"
    chunks = list(RrdReader(path).stream())
    entities = {c.entity_path for c in chunks}
    assert {"/world/trajectory", "/world/points", "/world/camera", "/world/camera/image"} <= entities
    camera = [c for c in chunks if c.entity_path == "/world/camera"]
    assert sum(c.num_rows for c in camera) == 12 and all("frame" in c.timeline_names for c in camera)
    images = [c for c in chunks if c.entity_path == "/world/camera/image"]
    columns = " ".join(str(c.to_record_batch().schema.names) for c in images)
    assert "EncodedImage" in columns and "Pinhole" in columns
    points = [c for c in chunks if c.entity_path == "/world/points"]
    assert points[0].is_static and sum(c.num_rows for c in points) >= 1
    batch = points[0].to_record_batch()
    positions = [n for n in batch.schema.names if "positions" in n.lower()]
    assert positions and np.asarray(batch.column(positions[0])[0].values.flatten()).size > 300
    assert oct(path.stat().st_mode & 0o777) == "0o644"
