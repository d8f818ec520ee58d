"""ATE / RPE / success by ETH3D's rules on synthetic trajectories with known answers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from manifests import to_table
from stages.common import Trajectory, format_tum_trajectory
from stages.evaluate import EvaluateConfig, evaluate_trajectory, evaluate_tum_file, trajectory_from_poses
from tests.export.frames_factory import make_frames, make_poses, random_trajectory

N = 60


@pytest.fixture
def truth() -> np.ndarray:
    return random_trajectory(N, np.random.default_rng(7))


def _ts(frames) -> np.ndarray:
    return np.asarray(frames.column("timestamp").to_numpy())


def _evaluate(frames, est: Trajectory | None, **kw):
    row = evaluate_trajectory("seq_a", frames, est, method="test", pass_=0, source="mem", **kw)
    to_table("evaluations", [row])  # every row fits the schema
    return row


def _affine_free_noise(positions: np.ndarray, rms_m: float, rng: np.random.Generator) -> np.ndarray:
    """[N x 3] offsets with zero mean, uncorrelated with the positions, of RMS norm ``rms_m``: the SE(3)
    alignment of positions + offsets onto positions is then the identity."""
    basis = np.hstack([np.ones((len(positions), 1)), positions])  # affine functions of the positions
    noise = rng.normal(size=positions.shape)
    noise -= basis @ np.linalg.lstsq(basis, noise, rcond=None)[0]
    return noise * rms_m / np.sqrt(np.mean(np.sum(noise**2, axis=1)))


def test_ground_truth_against_itself(tmp_path: Path, truth: np.ndarray) -> None:
    frames = make_frames(tmp_path, truth)
    row = _evaluate(frames, Trajectory(_ts(frames), truth))
    assert row["ate_se3_cm"] == pytest.approx(0, abs=1e-9)
    assert row["ate_sim3_cm"] == pytest.approx(0, abs=1e-9)
    assert row["sim3_scale"] == pytest.approx(1, abs=1e-12)
    assert row["rpe_trans_cm"] == pytest.approx(0, abs=1e-9)
    assert row["rpe_rot_deg"] == pytest.approx(0, abs=1e-5)
    assert row["num_frames"] == row["num_estimated"] == N
    assert row["success"] is True and row["error"] is None


def test_known_perturbation_gives_that_ate(tmp_path: Path, truth: np.ndarray) -> None:
    frames = make_frames(tmp_path, truth)
    rng = np.random.default_rng(3)
    gt_pos = truth[:, :3, 3]
    offsets = _affine_free_noise(gt_pos, 0.04, rng)
    est = truth.copy()
    est[:, :3, 3] += offsets
    row = _evaluate(frames, Trajectory(_ts(frames), est))
    assert row["ate_se3_cm"] == pytest.approx(4.0, abs=1e-6)
    # Sim(3) analytically: c = tr(C) / (tr(C) + m), ATE^2 = (1 - c)^2 tr(C) + c^2 m, with C the position
    # covariance and m the mean squared offset (the cross terms vanish by construction).
    tr_c = np.mean(np.sum((gt_pos - gt_pos.mean(0)) ** 2, axis=1))
    m = 0.04**2
    c = tr_c / (tr_c + m)
    assert row["sim3_scale"] == pytest.approx(c, abs=1e-9)
    assert row["ate_sim3_cm"] == pytest.approx(100 * np.sqrt((1 - c) ** 2 * tr_c + c**2 * m), abs=1e-6)
    assert row["success"] is True


def test_large_perturbation_fails(tmp_path: Path, truth: np.ndarray) -> None:
    frames = make_frames(tmp_path, truth)
    est = truth.copy()
    est[:, :3, 3] += _affine_free_noise(truth[:, :3, 3], 0.12, np.random.default_rng(4))
    row = _evaluate(frames, Trajectory(_ts(frames), est))
    assert row["ate_se3_cm"] == pytest.approx(12.0, abs=1e-6)
    assert row["success"] is False and row["error"] is None
    assert _evaluate(frames, Trajectory(_ts(frames), est), conf=EvaluateConfig(success_threshold_cm=15))["success"]


def test_rigid_motion_is_removed_and_rpe_is_alignment_free(tmp_path: Path, truth: np.ndarray) -> None:
    frames = make_frames(tmp_path, truth)
    world = np.eye(4)
    world[:3, :3] = Rotation.random(random_state=5).as_matrix()
    world[:3, 3] = [1.0, -3.0, 0.5]
    row = _evaluate(frames, Trajectory(_ts(frames), world @ truth))
    assert row["ate_se3_cm"] == pytest.approx(0, abs=1e-9)
    assert row["rpe_trans_cm"] == pytest.approx(0, abs=1e-9)
    assert row["rpe_rot_deg"] == pytest.approx(0, abs=1e-5)


def test_sim3_recovers_a_scaled_and_moved_copy(tmp_path: Path, truth: np.ndarray) -> None:
    frames = make_frames(tmp_path, truth)
    s = 0.37
    R = Rotation.random(random_state=6).as_matrix()
    est = truth.copy()
    est[:, :3, :3] = R @ truth[:, :3, :3]
    est[:, :3, 3] = s * truth[:, :3, 3] @ R.T + np.array([2.0, 0.0, -1.0])
    row = _evaluate(frames, Trajectory(_ts(frames), est))
    assert row["ate_sim3_cm"] == pytest.approx(0, abs=1e-9)
    assert row["sim3_scale"] == pytest.approx(1 / s, rel=1e-12)
    assert row["ate_se3_cm"] > 1.0  # SE(3) cannot undo a scale
    assert row["success"] is False


def test_lost_tail_is_held_penalised_and_not_counted(tmp_path: Path, truth: np.ndarray) -> None:
    frames = make_frames(tmp_path, truth)
    ts = _ts(frames)
    lost = 10
    row = _evaluate(frames, Trajectory(ts[:-lost], truth[:-lost]))
    held = truth.copy()
    held[-lost:] = truth[-lost - 1]
    expected = _evaluate(frames, Trajectory(ts, held))
    assert row["ate_se3_cm"] == pytest.approx(expected["ate_se3_cm"], abs=1e-9)
    assert row["ate_se3_cm"] > 0.1
    assert row["num_estimated"] == N - lost and row["num_frames"] == N
    assert row["success"] is False


def test_gap_is_interpolated_and_not_counted(tmp_path: Path, truth: np.ndarray) -> None:
    # A straight, constant-velocity, constant-orientation stretch: interpolation over the gap is exact.
    poses = np.tile(np.eye(4), (N, 1, 1))
    poses[:, :3, 3] = np.stack([np.linspace(0, 1, N), np.linspace(0, 0.5, N) ** 2, np.zeros(N)], axis=1)
    poses[20:30, :3, 3] = poses[20, :3, 3] + (poses[30, :3, 3] - poses[20, :3, 3]) * np.linspace(0, 1, 11)[:10, None]
    frames = make_frames(tmp_path, poses)
    keep = [i for i in range(N) if not 21 <= i <= 29]
    row = _evaluate(frames, Trajectory(_ts(frames)[keep], poses[keep]))
    assert row["ate_se3_cm"] == pytest.approx(0, abs=1e-9)
    assert row["num_estimated"] == N - 9
    assert row["success"] is False  # not every frame has a pose


def test_frames_without_ground_truth_are_ignored(tmp_path: Path, truth: np.ndarray) -> None:
    no_gt = {5, 6, 30, N - 1}
    frames = make_frames(tmp_path, [None if i in no_gt else truth[i] for i in range(N)])
    est = truth.copy()
    for i in no_gt:
        est[i, :3, 3] += 5.0  # garbage where there is nothing to compare with
    row = _evaluate(frames, Trajectory(_ts(frames), est))
    assert row["num_frames"] == N - len(no_gt) == row["num_estimated"]
    assert row["ate_se3_cm"] == pytest.approx(0, abs=1e-9)
    assert row["rpe_trans_cm"] == pytest.approx(0, abs=1e-9)  # pairs touching a no-gt frame are skipped
    assert row["success"] is True


def test_estimate_timestamps_within_a_millisecond_count(tmp_path: Path, truth: np.ndarray) -> None:
    frames = make_frames(tmp_path, truth)
    ts = _ts(frames).copy()
    ts[::2] += 0.0008  # printed with fewer decimals, say
    ts[1::4] += 0.004  # genuinely elsewhere
    row = _evaluate(frames, Trajectory(ts, truth))
    assert row["num_estimated"] == N - len(range(1, N, 4))


def test_unevaluable_cases_give_rows_with_errors(tmp_path: Path, truth: np.ndarray) -> None:
    no_gt = make_frames(tmp_path, None, n=5)
    row = _evaluate(no_gt, Trajectory(_ts(no_gt), truth[:5]))
    assert row["success"] is False and "ground truth" in row["error"] and row["num_frames"] == 0
    frames = make_frames(tmp_path, truth)
    for est in (None, Trajectory(np.zeros(0), np.zeros((0, 4, 4)))):
        row = _evaluate(frames, est)
        assert row["success"] is False and row["error"] == "no estimated poses" and row["ate_se3_cm"] is None
    nan = truth.copy()
    nan[3, 0, 3] = np.nan
    assert "NaN" in _evaluate(frames, Trajectory(_ts(frames), nan))["error"]


def test_single_held_pose_has_no_sim3(tmp_path: Path, truth: np.ndarray) -> None:
    frames = make_frames(tmp_path, truth)
    row = _evaluate(frames, Trajectory(_ts(frames)[:1], truth[:1]))
    gt_pos = truth[:, :3, 3]
    spread = np.sqrt(np.mean(np.sum((gt_pos - gt_pos.mean(0)) ** 2, axis=1)))
    assert row["ate_se3_cm"] == pytest.approx(100 * spread, rel=1e-9)
    assert row["ate_sim3_cm"] is None and row["sim3_scale"] is None
    assert row["num_estimated"] == 1 and row["success"] is False


def test_trajectory_from_poses_and_tum_files(tmp_path: Path, truth: np.ndarray) -> None:
    frames = make_frames(tmp_path, truth)
    order = list(range(N))[::-1]
    traj = trajectory_from_poses(make_poses(frames, truth, keep=order))
    np.testing.assert_array_equal(traj.timestamps, _ts(frames))
    np.testing.assert_array_equal(traj.world_from_cam, truth)
    path = tmp_path / "other_tool.txt"
    path.write_text(format_tum_trajectory(traj))
    row = evaluate_tum_file("seq_a", frames, path, method="other")
    assert row["trajectory"] == str(path) and row["pass"] is None
    # TUM files print timestamps to 1 us; at ~1.5 m/s that moves interpolated poses by ~1 um.
    assert row["ate_se3_cm"] == pytest.approx(0, abs=1e-3) and row["success"]


def test_trajectory_from_poses_refuses_mixed_tables(tmp_path: Path, truth: np.ndarray) -> None:
    frames = make_frames(tmp_path, truth[:3])
    import pyarrow as pa

    mixed = pa.concat_tables([make_poses(frames, truth[:3], pass_=0), make_poses(frames, truth[:3], pass_=1)])
    with pytest.raises(ValueError, match="pass"):
        trajectory_from_poses(mixed)


def test_frames_of_another_sequence_are_a_caller_error(tmp_path: Path, truth: np.ndarray) -> None:
    frames = make_frames(tmp_path, truth, sequence="seq_b")
    with pytest.raises(ValueError, match="seq_b"):
        _evaluate(frames, Trajectory(_ts(frames), truth))


def test_estimate_in_another_clock_is_not_evaluated(tmp_path: Path, truth: np.ndarray) -> None:
    frames = make_frames(tmp_path, truth)
    row = _evaluate(frames, Trajectory(_ts(frames) + 1000.0, truth))
    assert row["ate_se3_cm"] is None and not row["success"]
    assert "do not overlap" in row["error"] and "same clock" in row["error"]


def test_a_single_held_pose_earns_no_auc(tmp_path: Path, truth: np.ndarray) -> None:
    from stages.evaluate import summarize_evaluations

    frames = make_frames(tmp_path, truth)
    single = _evaluate(frames, Trajectory(_ts(frames)[:1], truth[:1]))
    assert single["num_estimated"] == 1 and not single["success"] and single["ate_se3_cm"] is not None
    summary = summarize_evaluations(to_table("evaluations", [single]), thresholds_cm=(1e6,))
    assert summary.auc == {1e6: 0.0}


def _smooth_path(t: np.ndarray) -> np.ndarray:
    """[len(t) x 4 x 4] a hand-held-like smooth path: rolling and panning by up to ~17 deg, a slow drift."""
    rotvec = np.stack([0.3 * np.sin(np.pi * t), 0.2 * np.sin(0.6 * np.pi * t + 1.0), 0.1 * np.cos(0.8 * np.pi * t)], 1)
    poses = np.tile(np.eye(4), (len(t), 1, 1))
    poses[:, :3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    poses[:, :3, 3] = np.stack([0.2 * np.sin(0.3 * t), 0.1 * t, 0.05 * np.cos(0.5 * t)], 1)
    return poses


def test_clock_check_finds_an_offset_between_the_clocks(tmp_path: Path) -> None:
    t = np.arange(N) / 30.0
    frames = make_frames(tmp_path, _smooth_path(t), t0=0.0)
    ts = _ts(frames)
    # images taken 12 ms before their timestamps: the pose stamped t is the true pose at t - 12 ms
    est = Trajectory(ts, _smooth_path(ts - 0.012))
    row = _evaluate(frames, est)
    assert row["clock_offset_s"] == pytest.approx(-0.012, abs=0.0015)
    assert row["rot_err_mean_at_clock_offset_deg"] < 0.1 * row["rot_err_mean_deg"]
    shifted = _evaluate(frames, est, conf=EvaluateConfig(time_offset_s=-0.012))
    assert shifted["rot_err_mean_deg"] == pytest.approx(row["rot_err_mean_at_clock_offset_deg"], abs=0.02)
    assert shifted["num_estimated"] == N  # coverage is judged on the estimate's own timestamps
    assert shifted["clock_offset_s"] == pytest.approx(-0.012, abs=0.0015)  # searched around the applied offset

    exact = _evaluate(frames, Trajectory(ts, _smooth_path(ts)))
    assert exact["clock_offset_s"] == pytest.approx(0.0, abs=1e-9)
    off = _evaluate(frames, Trajectory(ts, _smooth_path(ts)), conf=EvaluateConfig(clock_search_s=0.0))
    assert off["clock_offset_s"] is None and off["rot_err_mean_at_clock_offset_deg"] is None


@pytest.mark.parametrize("kwargs", [{"time_offset_s": float("nan")}, {"clock_search_s": -1.0}, {"clock_step_s": 0.0}])
def test_evaluate_config_refuses_bad_clock_settings(kwargs: dict) -> None:
    with pytest.raises(ValueError, match="evaluate"):
        EvaluateConfig(**kwargs)
