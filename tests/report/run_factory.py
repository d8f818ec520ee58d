"""A small run directory with known poses, fast to build: rendered synthetic sequences, ingested, with
'estimated' poses made from the ground truth (a known offset, pose kinds set), quality rows and pairs, so
the report, mesh and rerun tests need no estimator run."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from manifests import column_to_matrices, matrices_to_column, read_manifest, to_table, write_manifest
from pipeline.layout import RunLayout
from stages.export import poses_from_ground_truth
from stages.synth import family_config, write_sequences
from tests.pipeline.helpers import cli

LABEL = "rootsift-pass0"


def render(root: Path, count: int = 3, frames: int = 12, width: int = 96, height: int = 72, seed: int = 3) -> list[str]:
    """``count`` synthetic sequences (ETH3D layout, exact ground truth) under ``root``; their names."""
    config = family_config("easy", num_frames=frames, width=width, height=height)
    return [p.name for p in write_sequences(root, count, config, seed=seed, prefix="scene")]


def poses_table(frames, kinds: list[str], offset_m: float = 0.0):  # noqa: ANN001, ANN201
    """A POSES table (rootsift, pass 0) from the ground truth with an x offset growing to ``offset_m``."""
    gt = poses_from_ground_truth(frames)
    mats, _ = column_to_matrices(gt.column("world_from_cam"))
    mats = mats.copy()
    mats[:, 0, 3] += np.linspace(0.0, offset_m, len(mats))
    return to_table("poses", {
        "sequence": gt.column("sequence"), "frame_index": gt.column("frame_index"), "timestamp": gt.column("timestamp"),
        "world_from_cam": matrices_to_column(mats), "method": ["rootsift"] * len(mats), "pass": [0] * len(mats),
        "confidence": [1.0] * len(mats), "pose_kind": kinds,
    }), mats


def quality_row(sequence: str, n: int, interpolated: int, failed: bool) -> dict:
    return {"sequence": sequence, "method": "rootsift", "pass": 0, "num_frames": n, "min_pairs": 2,
            "share_with_min_pairs": 1.0, "median_residual_m": 0.004, "median_residual_deg": 0.2, "loops_proposed": 1,
            "loops_accepted": 1, "loops_rejected": 0, "pairs_dropped_by_sync": 0, "components": 1,
            "frames_interpolated": interpolated, "depth_agreement": 0.5 if failed else 0.93,
            "refinement": "bundle", "refinement_gain": 1.2, "runtime_s": 3.5, "likely_failed": failed,
            "reason": "depth agreement 0.50 < 0.60" if failed else None}


def pair_rows(sequence: str, mats: np.ndarray, window: int = 3) -> list[dict]:
    rows = []
    for i in range(len(mats)):
        for j in range(i + 1, min(len(mats), i + window + 1)):
            rel = np.linalg.inv(mats[i]) @ mats[j]
            rows.append({"sequence": sequence, "i": i, "j": j, "cam_i_from_cam_j": rel.reshape(-1).tolist(),
                         "kind": "window", "method": "features", "step": "gart", "pass": 0, "num_matches": 200,
                         "num_inliers": 180, "inlier_ratio": 0.9, "residual_m": 0.01, "confidence": 1.0,
                         "accepted": True, "reason": None, "match_offset": None, "match_count": None})
    return rows


def build_run(tmp: Path, count: int = 3, frames: int = 12, ground_truth: bool = True, all_interpolated: str | None = None,
              evaluate: bool = True) -> tuple[Path, list[str]]:
    """Render, ingest, write poses/quality/pairs for every sequence (the second one flagged likely failed,
    the first one with two interpolated frames), evaluate. Returns (run dir, sequence names)."""
    data, run = tmp / "data", tmp / "run"
    names = render(data, count, frames)
    if not ground_truth:
        for name in names:
            (data / name / "groundtruth.txt").unlink()
    code, out = cli("ingest", "--dataset", "folder", "--root", data, "--run-dir", run)
    assert code == 0, out
    layout = RunLayout(run)
    for k, name in enumerate(names):
        frames_table = read_manifest(layout.frames(name), "frames")
        n = frames_table.num_rows
        kinds = ["registered"] * n
        if k == 0:
            kinds[3] = kinds[4] = "interpolated"
        if name == all_interpolated:
            kinds = ["interpolated"] * n
        if ground_truth:
            poses, mats = poses_table(frames_table, kinds, offset_m=0.002 * (k + 1))
        else:  # no ground truth: a straight path the cameras "estimated"
            mats = np.repeat(np.eye(4)[None], n, axis=0)
            mats[:, 0, 3] = np.linspace(0, 0.3, n)
            poses = to_table("poses", {
                "sequence": [name] * n, "frame_index": frames_table.column("index"),
                "timestamp": frames_table.column("timestamp"), "world_from_cam": matrices_to_column(mats),
                "method": ["rootsift"] * n, "pass": [0] * n, "pose_kind": kinds})
        meta = {"fingerprint": f"test-{name}-{k}", "runtime_s": "3.5"}
        write_manifest("poses", poses, layout.poses(LABEL, name), meta)
        write_manifest("quality", [quality_row(name, n, kinds.count("interpolated"), failed=(k == 1))],
                       layout.quality(LABEL, name), {"fingerprint": f"q-{name}"})
        write_manifest("pairs", pair_rows(name, mats), layout.pairs(LABEL, "sync", name), {"fingerprint": f"p-{name}"})
    if evaluate:
        code, out = cli("evaluate", "--run-dir", run)
        assert code == 0, out
    return run, names
