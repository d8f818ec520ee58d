"""Pass choice: a later pass keeps its own poses only when they lower the score of its signal (the
disagreement with dense odometry at wider gaps, or the dense depth residual); the true trajectory scores
lower than slightly wrong ones; in a run, pass 1 of identical features carries pass 0's poses forward, and a
worse pass 0 lets pass 1 keep its own (the unit reruns when pass 0 changes)."""

from __future__ import annotations


import numpy as np
import pyarrow as pa
import pytest

from manifests import column_to_matrices, read_manifest, read_metadata, write_manifest
from pipeline.config import RunConfig
from pipeline.context import RunContext
from pipeline.runner import run_stage
from pipeline.steps import IngestStep
from pipeline.steps.estimate_steps import estimator_steps
from stages.refine.consistency import odometry_disagreement, pair_residuals
from stages.refine.pass_choice import PassChoiceConfig, choose_pass

from .conftest import render


def _stretched(truth: np.ndarray, factor: float) -> np.ndarray:
    out = truth.copy()
    out[:, :3, 3] = truth[:1, :3, 3] + factor * (truth[:, :3, 3] - truth[:1, :3, 3])
    return out


def test_the_true_trajectory_has_the_lowest_depth_residual(easy_frames: pa.Table) -> None:
    rows = easy_frames.to_pylist()
    truth, _ = column_to_matrices(easy_frames.column("gt_world_from_cam"))
    table = pair_residuals(rows, [truth, _stretched(truth, 0.9), _stretched(truth, 1.1)], gaps=(4, 8))
    assert table.shape[0] == 3 and table.shape[1] > 0
    right, short, long_ = table.mean(axis=1)
    assert right < short and right < long_, (right, short, long_)


def test_a_trajectory_that_moves_frames_out_of_view_scores_the_cap(easy_frames: pa.Table) -> None:
    rows = easy_frames.to_pylist()
    truth, _ = column_to_matrices(easy_frames.column("gt_world_from_cam"))
    away = truth.copy()
    away[0, :3, 3] += np.array([0.0, 0.0, 50.0])  # frame 0 far away: its pair sees nothing of the other frame
    table, alone = pair_residuals(rows, [truth, away], gaps=(4,)), pair_residuals(rows[:1], [truth[:1]])
    assert alone.size == 0  # nothing overlaps at all: no score
    right, gone = table.mean(axis=1)
    assert table.shape[1] > 0 and gone > right  # the lost pair counts against it


def test_the_odometry_disagreement_sees_millimetres_that_the_depth_residual_hardly_does(easy_frames: pa.Table) -> None:
    rows = easy_frames.to_pylist()
    truth, _ = column_to_matrices(easy_frames.column("gt_world_from_cam"))
    noisy = truth.copy()
    noisy[:, :3, 3] += 0.003 * np.random.default_rng(0).standard_normal((len(truth), 3))  # 3 mm per axis
    table = odometry_disagreement(rows, [truth, noisy], gaps=(4, 8))
    assert table.shape[0] == 2 and table.shape[1] >= 16  # of 20 pairs: the two starts agree on nearly all
    right, wrong = np.sqrt(table.mean(axis=1))
    assert right < 0.002 and wrong > 0.004, (right, wrong)  # the truth within the odometry's own error
    depth = pair_residuals(rows, [truth, noisy], gaps=(4, 8)).mean(axis=1)
    assert wrong / right > 2 * depth[1] / depth[0], (right, wrong, depth)


@pytest.mark.parametrize("signal", ["odometry", "depth"])
def test_the_later_pass_is_kept_only_when_it_is_better(easy_frames: pa.Table, signal: str) -> None:
    rows = easy_frames.to_pylist()
    truth, _ = column_to_matrices(easy_frames.column("gt_world_from_cam"))
    wrong = _stretched(truth, 1.3)  # 10% is within the depth residual's noise on 16 slow frames
    config = PassChoiceConfig(gaps=(4, 8), signal=signal)
    better = choose_pass(rows, truth, wrong, config)
    assert better.keep_new and better.signal == signal and better.pairs > 0
    worse = choose_pass(rows, wrong, truth, config)
    assert not worse.keep_new and worse.residual_kept == worse.residual_previous
    assert not choose_pass(rows, truth, truth, config).keep_new  # a tie goes to the earlier pass


def test_without_odometry_pairs_the_depth_residual_decides(easy_frames: pa.Table) -> None:
    rows = easy_frames.to_pylist()[:10]
    truth, _ = column_to_matrices(easy_frames.column("gt_world_from_cam"))
    choice = choose_pass(rows, truth[:10], _stretched(truth[:10], 1.5), PassChoiceConfig(gaps=(5, 8)))
    assert choice.signal == "depth" and choice.pairs > 0 and choice.keep_new  # 5 + 2 pairs: under 8


@pytest.fixture(scope="module")
def two_pass_run(tmp_path_factory: pytest.TempPathFactory) -> RunContext:
    root = tmp_path_factory.mktemp("pass_choice") / "data"
    render(root, "easy", "easy", 12, seed=31)
    (root / "dataset_list_training.txt").write_text("easy\n")
    config = RunConfig(dataset="folder", root=str(root), run_dir=str(root.parent / "run"))
    ctx = RunContext(config)
    run_stage(IngestStep(ctx), ctx.layout)
    for pass_ in (0, 1):
        for step in estimator_steps(ctx, pass_):
            report = run_stage(step, ctx.layout)
            assert not report.failed, report.failed
    return ctx


def test_identical_passes_carry_the_earlier_poses_forward(two_pass_run: RunContext) -> None:
    layout = two_pass_run.layout
    pass0 = read_manifest(layout.poses("rootsift-pass0", "easy"), "poses")
    pass1 = read_manifest(layout.poses("rootsift-pass1", "easy"), "poses")
    np.testing.assert_array_equal(column_to_matrices(pass1.column("world_from_cam"))[0],
                                  column_to_matrices(pass0.column("world_from_cam"))[0])
    assert set(pass1.column("pass").to_pylist()) == {1}
    q0 = read_manifest(layout.quality("rootsift-pass0", "easy"), "quality").to_pylist()[0]
    q1 = read_manifest(layout.quality("rootsift-pass1", "easy"), "quality").to_pylist()[0]
    assert q0["poses_from_pass"] == 0 and q0["depth_residual"] is None
    assert q1["poses_from_pass"] == 0 and q1["pass"] == 1
    assert q1["depth_residual"] == pytest.approx(q1["depth_residual_rejected"])
    assert q1["pass_choice_signal"] in ("odometry", "depth")


def test_a_worse_earlier_pass_lets_the_later_keep_its_own_poses(two_pass_run: RunContext) -> None:
    layout = two_pass_run.layout
    path = layout.poses("rootsift-pass0", "easy")
    pass0 = read_manifest(path, "poses")
    frames = read_manifest(layout.frames("easy"), "frames")
    truth, _ = column_to_matrices(frames.column("gt_world_from_cam"))
    estimate, _ = column_to_matrices(pass0.column("world_from_cam"))
    worse = _stretched(estimate, 1.15)
    meta = read_metadata(path)
    rows = pass0.to_pylist()
    for row, pose in zip(rows, worse):
        row["world_from_cam"] = pose.reshape(-1).tolist()
    write_manifest("poses", rows, path, {**meta, "fingerprint": "changed-pass0"})
    refine = estimator_steps(two_pass_run, 1)[-1]
    report = run_stage(refine, layout)
    assert report.written == ["refine/rootsift-pass1/easy"], report
    q1 = read_manifest(layout.quality("rootsift-pass1", "easy"), "quality").to_pylist()[0]
    assert q1["poses_from_pass"] == 1 and q1["depth_residual"] < q1["depth_residual_rejected"]
    own = column_to_matrices(read_manifest(layout.poses("rootsift-pass1", "easy"), "poses").column("world_from_cam"))[0]
    def motion(poses: np.ndarray) -> np.ndarray:  # camera positions in the first camera's frame
        return (np.linalg.inv(poses[0]) @ poses)[:, :3, 3]

    assert not np.allclose(own, worse)
    assert np.linalg.norm(motion(own) - motion(truth), axis=1).max() < 0.03


def test_a_gain_carried_by_a_few_frame_pairs_is_not_enough(monkeypatch: pytest.MonkeyPatch) -> None:
    import stages.refine.pass_choice as pass_choice

    rng = np.random.default_rng(3)
    previous = 0.008 + 0.001 * rng.standard_normal(100)
    spread_out = previous * 0.95 + 0.0002 * rng.standard_normal(100)  # 5% lower on nearly every pair
    few = previous.copy()
    few[:2] -= 0.05 * previous.sum() / 2  # the same total drop, all of it in two pairs
    poses = np.tile(np.eye(4), (3, 1, 1))
    for new, kept in ((spread_out, True), (few, False)):
        monkeypatch.setattr(pass_choice, "pair_residuals", lambda *a, new=new, **k: np.stack([new, previous]))
        choice = choose_pass([{}] * 3, poses, poses, PassChoiceConfig(signal="depth"))
        assert choice.keep_new is kept, choice
        assert choice.residual_new == pytest.approx(new.mean())
        monkeypatch.setattr(pass_choice, "odometry_disagreement", lambda *a, new=new, **k: np.stack([new, previous]))
        choice = choose_pass([{}] * 3, poses, poses, PassChoiceConfig())
        assert choice.keep_new is kept and choice.signal == "odometry", choice
        assert choice.residual_new == pytest.approx(np.sqrt(new.mean()))
