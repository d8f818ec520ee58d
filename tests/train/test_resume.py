"""A training run SIGKILLed after its first checkpoint resumes from it and ends with exactly the weights
and losses of an uninterrupted run (2 + 2 steps at 48x64); a state made with other settings is refused."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import torch

from manifests import write_manifest
from stages.train import FAULT_ENV, TrainStateError, load_state, train

from .conftest import REPO_ROOT, tiny_config

SCRIPT = """
import logging, sys
logging.basicConfig(level=logging.INFO)
from manifests import read_manifest
from stages.train import train
from tests.train.conftest import tiny_config
tables = [read_manifest(p, "frames") for p in sys.argv[2:]]
train(tables, sys.argv[1], tiny_config(steps=4, checkpoint_every=2))
"""


def _run(out: Path, frames: list[Path], fault: int | None) -> subprocess.CompletedProcess:
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "PYTHONPATH": str(REPO_ROOT)}
    env.pop(FAULT_ENV, None)
    if fault is not None:
        env[FAULT_ENV] = str(fault)
    return subprocess.run([sys.executable, "-c", SCRIPT, str(out), *map(str, frames)], env=env, cwd=REPO_ROOT,
                          capture_output=True, text=True, timeout=300)


def test_killed_run_resumes_and_ends_as_an_uninterrupted_one(tiny_tables, tmp_path: Path) -> None:
    frames = [write_manifest("frames", t, tmp_path / f"{k}.parquet", {"fingerprint": str(k)})
              for k, t in enumerate(tiny_tables)]
    killed = _run(tmp_path / "killed", frames, fault=3)  # dies after step 3, before its checkpoint
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    assert load_state(tmp_path / "killed" / "state.pt")["step"] == 2
    resumed = _run(tmp_path / "killed", frames, fault=None)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert "resuming from step 2 of 4" in resumed.stderr
    threads = torch.get_num_threads()
    try:  # the uninterrupted run, in this process (same settings, one thread as in the subprocesses)
        train(tiny_tables, tmp_path / "whole", tiny_config(steps=4, checkpoint_every=2))
    finally:
        torch.set_num_threads(threads)
    a = load_state(tmp_path / "killed" / "state.pt")
    b = load_state(tmp_path / "whole" / "state.pt")
    assert a["step"] == b["step"] == 4
    for key in b["model"]:
        assert torch.equal(a["model"][key], b["model"][key]), key
    losses = [pq.read_table(p / "history.parquet").column("loss").to_pylist() for p in (tmp_path / "killed", tmp_path / "whole")]
    assert losses[0] == losses[1] and len(losses[0]) == 4


def test_resume_with_other_settings_is_refused_naming_the_state(tiny_tables, tmp_path: Path) -> None:
    train(tiny_tables, tmp_path, tiny_config(steps=2))
    with pytest.raises(TrainStateError, match=r"state\.pt: made with other settings.*views"):
        train(tiny_tables, tmp_path, tiny_config(steps=2, views=2))
    redone = train(tiny_tables, tmp_path, tiny_config(steps=2, views=2), resume=False)  # --no-resume
    assert redone.resumed_from == 0
