"""The keypoint path's finetune stage in the pipeline: `annotate` runs pass 0 -> finetune -> pass 1 by
default (rootsift), pass 1 keeps pass 0's keypoints, the quality manifest records the held-aside check,
a rerun skips, a killed fine-tuning resumes to the same checkpoint bit for bit, and a corrupt checkpoint
fails pass 1's features naming the file."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from manifests import read_manifest
from pipeline.config import RunConfig
from pipeline.context import RunContext
from pipeline.runner import run_stage
from pipeline.state import StateStore
from pipeline.steps.estimate_steps import FeaturesStep
from pipeline.steps.finetune_step import checkpoints_manifest, pass_context, tuned_checkpoint_path
from stages.common.feature_store import FeatureStore
from stages.synth import family_config, write_sequence
from stages.train.keypoint_descriptor import FAULT_ENV, file_sha256
from tests.pipeline.helpers import cli

from .conftest import REPO_ROOT
from .keypoint_finetune_run import finetune_again

SETTINGS = ("--set", "keypoint_finetune.holdout_gaps=[4]", "--set", "keypoint_finetune.budget_s=1000",
            "--set", "keypoint_finetune.steps=20", "--set", "keypoint_finetune.checkpoint_every=5",
            "--set", "keypoint_finetune.batch=128", "--set", "keypoint_finetune.min_validation_gain=0")


@pytest.fixture(scope="module")
def annotated(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, str]:
    """One 12-frame easy sequence at 160x120 annotated up to pass 1 with the default backend."""
    base = tmp_path_factory.mktemp("kp_run")
    write_sequence(base / "data" / "tiny", family_config("easy", num_frames=12, width=160, height=120), seed=5)
    code, out = cli("annotate", "--dataset", "folder", "--root", base / "data", "--run-dir", base / "run",
                    "--until", "finetune", *SETTINGS)
    assert code == 0, out
    return base / "data", base / "run", out


def test_annotate_runs_pass0_finetune_pass1_by_default(annotated) -> None:
    _, run, _ = annotated
    ctx = RunContext(RunConfig.load(run))
    store = StateStore(ctx.layout)
    for unit in ("refine/rootsift-pass0/tiny", "finetune/rootsift-pass1/all", "features/rootsift-pass1/tiny",
                 "refine/rootsift-pass1/tiny"):
        record = store.read(unit)
        assert record is not None and record.status == "done", unit
    row = read_manifest(checkpoints_manifest(ctx, "rootsift-pass1"), "checkpoints").to_pylist()[0]
    assert row["steps"] == 20 and row["sequences"] == ["tiny"] and row["parent"] == "rootsift"
    assert Path(row["path"]) == tuned_checkpoint_path(ctx, 0).resolve() and row["sha256"] == file_sha256(Path(row["path"]))
    # Pass 1: pass 0's keypoints, new descriptors.
    s0 = FeatureStore.from_manifest(read_manifest(ctx.layout.features("rootsift-pass0", "tiny"), "features"))
    s1 = FeatureStore.from_manifest(read_manifest(ctx.layout.features("rootsift-pass1", "tiny"), "features"))
    np.testing.assert_array_equal(s0.keypoints, s1.keypoints)
    assert not np.array_equal(s0.descriptors, s1.descriptors)
    quality = read_manifest(ctx.layout.quality("rootsift-pass1", "tiny"), "quality").to_pylist()[0]
    assert quality["adapt_holdout_pairs"] >= 1
    assert quality["adapt_inliers_rootsift"] > 0 and quality["adapt_inliers_adapted"] > 0
    assert quality["poses_from_pass"] in (0, 1)
    q0 = read_manifest(ctx.layout.quality("rootsift-pass0", "tiny"), "quality").to_pylist()[0]
    assert q0["adapt_holdout_pairs"] is None  # pass 0 has nothing to compare


def test_rerun_skips_and_no_finetune_skips_pass1(annotated) -> None:
    root, run, _ = annotated
    code, out = cli("annotate", "--dataset", "folder", "--root", root, "--run-dir", run, "--until", "finetune", *SETTINGS)
    assert code == 0 and "finetune: 0 written, 1 skipped" in out, out
    code, out = cli("annotate", "--dataset", "folder", "--root", root, "--run-dir", run, "--until", "finetune",
                    "--no-finetune", *SETTINGS)
    assert code == 0 and "finetune:" not in out and "rootsift-pass1" not in out, out


def test_killed_finetune_resumes_to_the_same_checkpoint(annotated, tmp_path: Path) -> None:
    _, run, _ = annotated
    copy = tmp_path / "run"
    shutil.copytree(run, copy)  # its feature manifests still name the original stores (read only)
    ctx = RunContext(RunConfig.load(copy))
    checkpoint = tuned_checkpoint_path(ctx, 0)
    expected = file_sha256(checkpoint)
    for name in ("checkpoint.pt", "state.pt"):
        (checkpoint.parent / name).unlink()
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT), FAULT_ENV: "12", "OMP_NUM_THREADS": "1"}
    killed = subprocess.run([sys.executable, "-m", "tests.train.keypoint_finetune_run", str(copy)], env=env,
                            cwd=REPO_ROOT, capture_output=True, text=True, timeout=300)
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    assert not checkpoint.exists() and (checkpoint.parent / "state.pt").is_file()
    report = finetune_again(copy)
    assert report.written == ["finetune/rootsift-pass1/all"]
    assert "resumed at 10" in StateStore(ctx.layout).read("finetune/rootsift-pass1/all").summary
    assert file_sha256(checkpoint) == expected


def test_pass1_is_skipped_when_the_fine_tuning_keeps_rootsift(annotated, tmp_path: Path) -> None:
    root, run, _ = annotated
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    # A learning rate too small to change any match: validation ties, and ties go to RootSIFT.
    code, out = cli("annotate", "--dataset", "folder", "--root", root, "--run-dir", copy, "--until", "finetune",
                    *SETTINGS, "--set", "keypoint_finetune.lr=1e-12")
    assert code == 0 and "finetune: 1 written" in out and "Skipping pass 1: the fine-tuning kept plain RootSIFT" in out, out


def test_corrupt_checkpoint_fails_pass1_naming_the_file(annotated, tmp_path: Path) -> None:
    _, run, _ = annotated
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    ctx1 = pass_context(RunContext(RunConfig.load(copy)), 1)
    checkpoint = Path(ctx1.config.estimate.features.checkpoint)
    checkpoint.write_bytes(b"not a checkpoint")
    report = run_stage(FeaturesStep(ctx1, 1), ctx1.layout, force=True)
    assert report.failed and str(checkpoint) in str(report.failed), report.failed
