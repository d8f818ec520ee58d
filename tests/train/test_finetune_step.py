"""The finetune stage: one unit for the run, trains from the pass's checkpoint on every ingested sequence
without ground truth, writes a loadable per-run checkpoint and a `checkpoints` manifest, is skipped when
nothing changed, resumes after a kill, and is a no-op for rootsift."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq

from manifests import read_manifest
from pipeline.runner import run_stage
from pipeline.state import StateStore
from pipeline.steps.finetune_step import FinetuneStep, checkpoints_manifest, pass_context, tuned_checkpoint_path
from stages.train import FAULT_ENV
from syncmatch import load_checkpoint

from .conftest import REPO_ROOT
from .finetune_run import ingest_and_finetune, tiny_context


def test_finetune_writes_checkpoint_and_manifest(tiny_root: Path, tmp_path: Path) -> None:
    ctx, report = ingest_and_finetune(tiny_root, tmp_path / "run")
    assert report.written == ["finetune/syncmatch-pass1/all"] and not report.failed
    row = read_manifest(checkpoints_manifest(ctx, "syncmatch-pass1"), "checkpoints").to_pylist()[0]
    assert row["steps"] == 2 and row["parent"] == "random" and row["sequences"] == ["tiny_a", "tiny_b"]
    assert row["final_loss"] > 0 and row["num_frames"] == 16
    path = tuned_checkpoint_path(ctx, 0)
    assert Path(row["path"]) == path.resolve() and path.is_file()
    assert load_checkpoint(path)[1]["steps"] == 2
    # No ground truth was read: the held-aside clips are scored by their loss only.
    evaluation = pq.read_table(path.parent / "evaluation.parquet").to_pylist()
    assert evaluation and all(e["views_with_gt"] == 0 and e["rot_err_mean_deg"] is None for e in evaluation)
    # Pass 1 loads it; the run's own configuration is left as it was.
    assert pass_context(ctx, 1).config.estimate.features.checkpoint == str(path.resolve())
    assert ctx.config.estimate.features.checkpoint == "random"
    again = run_stage(FinetuneStep(ctx, 0), ctx.layout)
    assert again.skipped == ["finetune/syncmatch-pass1/all"]
    ctx.config.estimate.features.backend = "rootsift"
    assert FinetuneStep(ctx, 0).plan() == [] and tuned_checkpoint_path(ctx, 0) is None


def test_finetune_killed_mid_training_resumes(tiny_root: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "PYTHONPATH": str(REPO_ROOT), FAULT_ENV: "2"}
    killed = subprocess.run([sys.executable, "-m", "tests.train.finetune_run", str(tiny_root), str(run), "3"],
                            env=env, cwd=REPO_ROOT, capture_output=True, text=True, timeout=300)
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    ctx = tiny_context(tiny_root, run, steps=3)
    assert StateStore(ctx.layout).read("finetune/syncmatch-pass1/all") is None  # not recorded as done
    report = run_stage(FinetuneStep(ctx, 0), ctx.layout)
    assert report.written == ["finetune/syncmatch-pass1/all"]
    record = StateStore(ctx.layout).read("finetune/syncmatch-pass1/all")
    assert "3 steps" in record.summary and "resumed at 1" in record.summary
    assert load_checkpoint(tuned_checkpoint_path(ctx, 0))[1]["steps"] == 3
