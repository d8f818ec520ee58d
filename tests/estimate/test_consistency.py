"""The dense depth check of the quality verdict: the true trajectory agrees with the depth maps, a trajectory
with the wrong motion does not, and the verdict flags it; quality manifests written before the check read it
as null."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa

from manifests import column_to_matrices, read_manifest, write_manifest
from stages.refine.consistency import depth_agreement
from stages.refine.quality import QualityConfig


def test_true_motion_agrees_with_the_depth_maps_and_wrong_motion_does_not(easy_frames: pa.Table) -> None:
    rows = easy_frames.to_pylist()
    truth, _ = column_to_matrices(easy_frames.column("gt_world_from_cam"))
    registered = np.ones(len(rows), bool)
    right = depth_agreement(rows, truth, registered, gap=8)
    stretched = truth.copy()
    stretched[:, :3, 3] = truth[:1, :3, 3] + 4.0 * (truth[:, :3, 3] - truth[:1, :3, 3])  # motion 4x too long
    wrong = depth_agreement(rows, stretched, registered, gap=8)
    assert right is not None and right > 0.95
    assert wrong is not None and wrong < QualityConfig().min_depth_agreement < right, (right, wrong)


def test_the_verdict_flags_poor_depth_agreement() -> None:
    stats = {"num_frames": 20, "min_pairs": 2, "share_with_min_pairs": 1.0, "frames_interpolated": 0,
             "components": 1, "median_residual_m": 0.005, "median_residual_deg": 0.2}
    config = QualityConfig()
    assert not config.judge({**stats, "depth_agreement": 0.95})["likely_failed"]
    assert not config.judge({**stats, "depth_agreement": None})["likely_failed"]
    verdict = config.judge({**stats, "depth_agreement": 0.3})
    assert verdict["likely_failed"] and "depth maps agree on only 30%" in verdict["reason"]


def test_a_quality_manifest_from_before_the_check_reads_it_as_null(tmp_path: Path) -> None:
    from manifests.schemas import schema_for

    schema = schema_for("quality")
    row = {f.name: None for f in schema}
    row.update({"sequence": "s", "method": "rootsift", "pass": 0, "num_frames": 3, "min_pairs": 2,
                "share_with_min_pairs": 1.0, "loops_proposed": 0, "loops_accepted": 0, "loops_rejected": 0,
                "pairs_dropped_by_sync": 0, "components": 1, "frames_interpolated": 0, "likely_failed": False})
    path = write_manifest("quality", [row], tmp_path / "q.parquet", {})
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    added = ["depth_agreement", "pairs_rejected_by_depth", "short_pair_breaks", "poses_from_pass", "depth_residual",
             "depth_residual_rejected"]
    old = table.drop_columns(added).replace_schema_metadata(table.schema.metadata)
    pq.write_table(old, path)
    back = read_manifest(path, "quality")
    assert all(back.column(c).to_pylist() == [None] for c in added) and back.column_names == schema.names


def test_the_verdict_flags_poses_that_break_against_the_short_pairs() -> None:
    stats = {"num_frames": 150, "min_pairs": 2, "share_with_min_pairs": 1.0, "frames_interpolated": 0,
             "components": 1, "median_residual_m": 0.004, "median_residual_deg": 0.07, "depth_agreement": 0.999}
    config = QualityConfig()
    assert not config.judge({**stats, "short_pair_breaks": 0})["likely_failed"]
    assert not config.judge({**stats, "short_pair_breaks": None})["likely_failed"]  # a run from before the check
    verdict = config.judge({**stats, "short_pair_breaks": 2, "first_short_pair_break": 31})
    assert verdict["likely_failed"] and "across 2 frame boundaries (first: frames 31 | 32)" in verdict["reason"]
