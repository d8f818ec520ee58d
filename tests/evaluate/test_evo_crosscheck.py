"""Our ATE (SE(3), Sim(3)) and RPE agree with evo's on a random trajectory, to 1e-6."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stages.common import Trajectory, interpolate_trajectory
from stages.evaluate import evaluate_trajectory
from tests.export.frames_factory import make_frames, random_trajectory

evo_metrics = pytest.importorskip("evo.core.metrics", reason="evo is a test dependency (pip install evo)")
evo_trajectory = pytest.importorskip("evo.core.trajectory")


def _evo(ts: np.ndarray, poses: np.ndarray):
    return evo_trajectory.PoseTrajectory3D(poses_se3=list(poses), timestamps=ts)


def _evo_ape(gt, est, correct_scale: bool) -> float:
    est = copy.deepcopy(est)
    est.align(gt, correct_scale=correct_scale)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((gt, est))
    return ape.get_statistic(evo_metrics.StatisticsType.rmse)


def _evo_rpe(gt, est, relation) -> float:
    rpe = evo_metrics.RPE(relation, delta=1, delta_unit=evo_metrics.Unit.frames, all_pairs=False)
    rpe.process_data((gt, est))
    return rpe.get_statistic(evo_metrics.StatisticsType.rmse)


@pytest.fixture
def noisy_case(tmp_path: Path):
    rng = np.random.default_rng(11)
    truth = random_trajectory(80, rng)
    frames = make_frames(tmp_path, truth)
    ts = np.asarray(frames.column("timestamp").to_numpy())
    # A drifting, scaled, rotated, noisy estimate missing a few frames (interpolated) and its tail (held).
    world = np.eye(4)
    world[:3, :3] = Rotation.random(random_state=12).as_matrix()
    world[:3, 3] = [0.4, 1.0, -2.0]
    est = world @ truth
    est[:, :3, 3] = 1.3 * est[:, :3, 3] + np.cumsum(rng.normal(scale=0.01, size=(80, 3)), axis=0)
    est[:, :3, :3] = Rotation.from_rotvec(rng.normal(scale=0.02, size=(80, 3))).as_matrix() @ est[:, :3, :3]
    keep = [i for i in range(72) if i not in (10, 11, 40)]
    return frames, ts, truth, Trajectory(ts[keep], est[keep])


def test_ate_matches_evo(noisy_case) -> None:
    frames, ts, truth, estimate = noisy_case
    row = evaluate_trajectory("seq_a", frames, estimate, method="m", pass_=0, source="mem")
    synced, _ = interpolate_trajectory(estimate, ts, hold_ends=True)  # what ETH3D compares
    gt, est = _evo(ts, truth), _evo(ts, synced)
    assert row["ate_se3_cm"] == pytest.approx(100 * _evo_ape(gt, est, correct_scale=False), abs=1e-6)
    assert row["ate_sim3_cm"] == pytest.approx(100 * _evo_ape(gt, est, correct_scale=True), abs=1e-6)
    assert row["ate_sim3_cm"] < row["ate_se3_cm"]


def test_rpe_matches_evo(noisy_case) -> None:
    frames, ts, truth, estimate = noisy_case
    row = evaluate_trajectory("seq_a", frames, estimate, method="m", pass_=0, source="mem")
    synced, _ = interpolate_trajectory(estimate, ts, hold_ends=True)
    gt, est = _evo(ts, truth), _evo(ts, synced)
    rel = evo_metrics.PoseRelation
    assert row["rpe_trans_cm"] == pytest.approx(100 * _evo_rpe(gt, est, rel.translation_part), abs=1e-6)
    assert row["rpe_rot_deg"] == pytest.approx(_evo_rpe(gt, est, rel.rotation_angle_deg), abs=1e-6)

