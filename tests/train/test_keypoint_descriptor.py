"""The keypoint descriptor: identity at initialisation (RootSIFT matching reproduced), geometric positives
that agree with the true poses, training that lowers the held-out loss, kill-safe bit-identical resume,
and checkpoints whose corruption names the file."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from manifests import column_to_matrices
from stages.common import InputError
from stages.common.feature_store import FeatureStore
from stages.common.registration import RegistrationConfig, register_pairs
from stages.features import FeatureConfig, extract_sequence
from stages.features.adapt import adapt_sequence
from stages.ingest import IngestConfig, SequenceRef, ingest_sequence
from stages.synth import family_config, write_sequence
from stages.train.keypoint_descriptor import (
    FAULT_ENV,
    describe,
    file_sha256,
    is_identity,
    load_descriptor_checkpoint,
    save_descriptor_checkpoint,
    seeded_model,
    train_descriptor,
)
from stages.train.keypoint_pairs import geometric_positives, held_aside_frames, holdout_pairs, training_pairs

from .conftest import REPO_ROOT
from .keypoint_run import small_config, synthetic_positives


@pytest.fixture(scope="module")
def rootsift_sequence(tmp_path_factory: pytest.TempPathFactory) -> tuple[object, FeatureStore, list[dict], np.ndarray]:
    """20 frames of the easy family at 160x120 with RootSIFT features; (frames, store, rows, gt poses)."""
    root = tmp_path_factory.mktemp("kp")
    folder = write_sequence(root / "easy", family_config("easy", num_frames=20, width=160, height=120), seed=21)
    frames = ingest_sequence(SequenceRef("easy", folder, "train"), "folder", IngestConfig()).frames
    rows = extract_sequence(frames, root / "store", FeatureConfig(max_keypoints=400, min_keypoints=200))
    store = FeatureStore.open(root / "store", np.array([r["offset"] for r in rows]),
                              np.array([r["num_keypoints"] for r in rows]))
    gt, _ = column_to_matrices(frames.column("gt_world_from_cam"))
    return frames, store, rows, gt


def test_untrained_model_reproduces_rootsift_matching(rootsift_sequence, tmp_path: Path) -> None:
    _, store, rows, _ = rootsift_sequence
    model = seeded_model(7)
    adapted_rows = adapt_sequence(store, rows, tmp_path / "adapted", lambda d: describe(model, d), FeatureConfig())
    adapted = FeatureStore.open(tmp_path / "adapted", np.array([r["offset"] for r in adapted_rows]),
                                np.array([r["num_keypoints"] for r in adapted_rows]))
    np.testing.assert_array_equal(adapted.keypoints, store.keypoints)  # keypoints unchanged
    np.testing.assert_array_equal(adapted.points, store.points)
    np.testing.assert_allclose(np.asarray(adapted.descriptors, np.float32), np.asarray(store.descriptors, np.float32),
                               atol=1e-3)
    pairs = np.array([[0, 1], [0, 6], [3, 12], [5, 17]])
    plain = register_pairs(store, pairs, RegistrationConfig(), seed=0)
    same = register_pairs(adapted, pairs, RegistrationConfig(), seed=0)
    for a, b in zip(plain, same):
        assert a.num_matches == b.num_matches and a.num_inliers == b.num_inliers
        np.testing.assert_array_equal(a.matches, b.matches)
        np.testing.assert_allclose(a.cam_i_from_cam_j, b.cam_i_from_cam_j, atol=1e-9)


def test_geometric_positives_agree_with_the_true_poses(rootsift_sequence) -> None:
    frames, store, _, gt = rootsift_sequence
    intrinsics = np.stack([frames.column(c).to_numpy() for c in ("fx", "fy", "cx", "cy")], axis=1)
    pairs = np.array([[0, 2], [1, 9], [3, 15]])  # up to 12 frames apart: wider than the match window
    pos = geometric_positives(store, gt, intrinsics, pairs, pixel_tol=2.5, depth_tol=0.03, min_per_pair=5,
                              max_per_pair=10_000, seed=0)
    assert len(pos.frame_pairs) == 3 and len(pos) > 60
    frame_of = np.searchsorted(store.offsets, np.arange(len(store.keypoints)), side="right") - 1
    fa, fb = frame_of[pos.rows_a], frame_of[pos.rows_b]
    wa = np.einsum("kij,kj->ki", gt[fa][:, :3, :3], store.points[pos.rows_a]) + gt[fa][:, :3, 3]
    wb = np.einsum("kij,kj->ki", gt[fb][:, :3, :3], store.points[pos.rows_b]) + gt[fb][:, :3, 3]
    # The same surface point, up to the 2.5 px tolerance (about 6 cm at this image size and depth) and noise.
    np.testing.assert_allclose(wa, pos.world, atol=1e-4)
    assert np.median(np.linalg.norm(wa - wb, axis=1)) < 0.06
    # With poses drifting 30 cm per frame sideways, geometry finds (almost) nothing.
    wrong = gt.copy()
    wrong[:, :3, 3] += 0.3 * np.arange(len(gt))[:, None] * np.array([1.0, 0.0, 0.0])
    bad = geometric_positives(store, wrong, intrinsics, pairs, 2.5, 0.03, 5, 10_000, 0)
    assert len(bad) < 0.1 * len(pos)


def test_held_aside_frames_never_enter_training() -> None:
    usable = np.ones(40, bool)
    held = held_aside_frames(40, 4)
    train = training_pairs(usable, 4, (1, 2, 8, 16), 10_000, seed=0)
    test = holdout_pairs(usable, 4, (8, 12, 16), 100)
    assert not held[train].any() and held[test].all()
    assert set(np.unique(test[:, 1] - test[:, 0])) == {8, 12, 16}


def test_training_lowers_the_held_out_loss(tmp_path: Path) -> None:
    descriptors, train, held = synthetic_positives()
    result = train_descriptor(descriptors, train, tmp_path, small_config(steps=60), seed=1, budget_s=1e9,
                              heldout=held, run_fingerprint="t")
    assert result.steps == 60 and result.heldout_loss < 0.8 * result.heldout_loss_before
    model, meta = load_descriptor_checkpoint(result.checkpoint)
    assert meta["steps"] == 60 and not is_identity(model) and is_identity(seeded_model(1))
    out = describe(model, descriptors[:5])
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-5)


def test_budget_stops_training(tmp_path: Path) -> None:
    descriptors, train, _ = synthetic_positives()
    result = train_descriptor(descriptors, train, tmp_path, small_config(steps=50), seed=1, budget_s=0.0)
    assert result.stopped_by_budget and result.steps == 0


def test_killed_training_resumes_bit_identical(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT), FAULT_ENV: "6", "OMP_NUM_THREADS": "1"}
    killed = subprocess.run([sys.executable, "-m", "tests.train.keypoint_run", str(tmp_path / "a"), "12"], env=env,
                            cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    assert (tmp_path / "a" / "state.pt").is_file() and not (tmp_path / "a" / "checkpoint.pt").exists()
    from .keypoint_run import run

    run(tmp_path / "a", 12)  # resumes from the state of step 4
    run(tmp_path / "b", 12)  # uninterrupted
    assert file_sha256(tmp_path / "a" / "checkpoint.pt") == file_sha256(tmp_path / "b" / "checkpoint.pt")


def test_corrupt_checkpoint_names_the_file(tmp_path: Path) -> None:
    path = save_descriptor_checkpoint(tmp_path / "checkpoint.pt", seeded_model(0), {})
    load_descriptor_checkpoint(path)
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(InputError, match=str(path)):
        load_descriptor_checkpoint(path)
    with pytest.raises(InputError, match="does not exist"):
        load_descriptor_checkpoint(tmp_path / "missing.pt")


def test_row_stack_addresses_several_stores_as_one() -> None:
    from stages.train.keypoint_finetune import RowStack

    rng = np.random.default_rng(0)
    parts = [rng.standard_normal((n, 4)).astype(np.float16) for n in (3, 0, 5)]
    stack, whole = RowStack(parts), np.concatenate(parts)
    rows = np.array([7, 0, 3, 2, 5])
    np.testing.assert_array_equal(stack[rows], whole[rows].astype(np.float32))
    np.testing.assert_array_equal(stack[3:6], whole[3:6])
    assert len(stack) == 8 and stack.shape == (8, 4)


def test_the_step_budget_comes_from_the_number_of_frames() -> None:
    from stages.train.keypoint_descriptor import KeypointFinetuneConfig

    config = KeypointFinetuneConfig()  # 2 steps per frame, within [100, 2000]
    assert [config.step_budget(n) for n in (10, 140, 1000, 1140)] == [100, 280, 2000, 2000]
    with pytest.raises(ValueError, match="steps_per_frame"):
        KeypointFinetuneConfig(steps_per_frame=0)


def test_validation_pairs_are_every_kth_and_bounded() -> None:
    from stages.train.keypoint_finetune import validation_pairs

    assert np.flatnonzero(validation_pairs(20, 6, 48)).tolist() == [5, 11, 17]
    big = validation_pairs(2400, 6, 48)
    assert big.sum() == 48 and big[5] and big[2399 - (2399 - 5) % 6]  # first and last of the every-6th pairs
    assert not validation_pairs(20, 1, 48).any()
