"""Rotation error after one rotation alignment, the trivial-trajectory reference, and pictures."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from manifests import to_table
from stages.common import Trajectory
from stages.evaluate import (
    compare_with_ground_truth,
    evaluate_trajectory,
    plot_sequence,
    rotation_errors,
    summarize_evaluations,
    trivial_ate,
)
from tests.export.frames_factory import make_frames, random_trajectory

N = 40


def _ts(frames) -> np.ndarray:
    return np.asarray(frames.column("timestamp").to_numpy())


def _row(frames, est: Trajectory, method: str = "test") -> dict:
    row = evaluate_trajectory("seq_a", frames, est, method=method, pass_=0, source="mem")
    to_table("evaluations", [row])
    return row


def _pure_rotation(n: int, rng: np.random.Generator, jitter_m: float = 0.0) -> np.ndarray:
    """A camera turning on the spot (positions fixed up to ``jitter_m``)."""
    poses = np.tile(np.eye(4), (n, 1, 1))
    angles = np.linspace(0, 60, n)
    for i in range(n):
        poses[i, :3, :3] = Rotation.from_euler("yx", [angles[i], 0.3 * angles[i]], degrees=True).as_matrix()
        poses[i, :3, 3] = [1.0, 2.0, 0.5] + jitter_m * rng.normal(size=3)
    return poses


def test_rotation_error_of_a_rotated_and_perturbed_estimate(tmp_path: Path) -> None:
    truth = random_trajectory(N, np.random.default_rng(1))
    frames = make_frames(tmp_path, truth)
    # The estimate lives in a world rotated by 30 deg (invisible after alignment) and each camera is
    # turned by a known 2 deg about its own x axis, alternately one way and the other (an error no world
    # rotation can absorb).
    world = np.eye(4)
    world[:3, :3] = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    local = np.tile(np.eye(4), (N, 1, 1))
    local[:, :3, :3] = Rotation.from_euler("x", 2.0 * (-1.0) ** np.arange(N)[:, None], degrees=True).as_matrix()
    est = world @ truth @ local
    row = _row(frames, Trajectory(_ts(frames), est))
    assert row["rot_err_mean_deg"] == pytest.approx(2.0, abs=0.05)
    assert row["rot_err_median_deg"] == pytest.approx(2.0, abs=0.05)
    exact = _row(frames, Trajectory(_ts(frames), world @ truth))
    assert exact["rot_err_mean_deg"] == pytest.approx(0.0, abs=1e-6)
    angles, align = rotation_errors(truth[:, :3, :3], (world @ truth)[:, :3, :3])
    assert np.allclose(angles, 0, atol=1e-7)
    assert np.allclose(align, world[:3, :3].T, atol=1e-9)  # maps the estimate's world back onto the truth's


def test_trivial_reference_of_pure_rotation_is_zero_and_marks_a_constant_estimate(tmp_path: Path) -> None:
    truth = _pure_rotation(N, np.random.default_rng(2), jitter_m=0.002)
    frames = make_frames(tmp_path, truth)
    assert trivial_ate(truth[:, :3, 3]) == pytest.approx(0.0, abs=0.005)
    constant = np.tile(truth[0], (N, 1, 1))  # a "method" that never moves and never turns
    row = _row(frames, Trajectory(_ts(frames), constant), method="constant")
    assert row["trivial_ate_cm"] < 0.5
    assert row["ate_se3_cm"] < 10 and row["success"] is True  # passes the 10 cm rule ...
    assert row["trivial"] is True  # ... and is marked as saying nothing
    good_truth = random_trajectory(N, np.random.default_rng(3))
    frames_b = make_frames(tmp_path, good_truth, sequence="seq_b")
    good = evaluate_trajectory("seq_b", frames_b, Trajectory(_ts(frames_b), good_truth), method="constant",
                               pass_=0, source="mem")
    assert good["trivial"] is False and good["trivial_ate_cm"] > 5
    summary = summarize_evaluations(to_table("evaluations", [row, good]))
    assert summary.totals[0].trivial == 1
    md = summary.markdown({"seq_a": "constant-pass0/seq_a.png"})
    seq_a = next(line for line in md.splitlines() if line.startswith("| seq_a |"))
    assert "ok (trivial)" in seq_a and "[png](constant-pass0/seq_a.png)" in seq_a
    seq_b = next(line for line in md.splitlines() if line.startswith("| seq_b |"))
    assert "trivial)" not in seq_b and seq_b.rstrip().endswith("| - |")
    assert "trivial ATE cm" in md


def test_plot_is_a_valid_png(tmp_path: Path) -> None:
    import cv2

    truth = random_trajectory(N, np.random.default_rng(4))
    frames = make_frames(tmp_path, truth)
    keep = np.r_[0:15, 20:N]  # frames 15-19 have no estimate
    est = truth[keep].copy()
    est[:, :3, 3] += 0.01
    aligned = compare_with_ground_truth(frames, Trajectory(_ts(frames)[keep], est))
    assert aligned is not None and (~aligned.estimated).sum() == 5
    kinds = ["registered"] * len(keep)
    kinds[3] = "interpolated"
    kinds[30] = "bridged"
    out = plot_sequence(tmp_path / "reports" / "x" / "seq_a.png", aligned, title="seq_a",
                        pose_timestamps=_ts(frames)[keep], pose_kinds=kinds)
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert image is not None and image.shape[0] > 300 and image.shape[1] > 300
    assert image.std() > 10  # something was drawn
