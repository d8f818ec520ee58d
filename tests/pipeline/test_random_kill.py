"""SIGKILL a small `annotate` at random moments, let it finish: the same outputs as an uninterrupted run.

Unlike test_kill_resume (fixed crash points), the moments here are drawn at random (seeded) within the
measured duration of an uninterrupted run, so they land anywhere in the work: between stages, inside a
unit, in the middle of a write. Times are counted from a command's first log line: the interpreter and
its imports take most of a small run's time, and a kill there touches nothing. Kill k stops the k-th
resumed run after (moment k - moment k-1) of work: a resumed run skips what is done in a fraction of a
second, so it is killed at about the k-th moment of the whole run's work, and the kills spread over
every stage instead of piling up at the start. Whatever stages `annotate` runs are covered: every file
below the run directory's output folders is compared (see run_outputs), not a list of stages.
"""

from __future__ import annotations

import os
import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from .helpers import REPO
from .run_outputs import differences, snapshot, temporaries

SEED = int(os.environ.get("SYNCPOSE_KILL_SEED", "11"))  # another seed: other moments (for soak runs)
KILLS = int(os.environ.get("SYNCPOSE_KILL_COUNT", "2"))  # more for soak runs; make test-slow also runs 2 more
STARTED = re.compile(r"syncpose \S+ annotate: ")  # the first line a command logs (pipeline/cli.py _start)


def _command(data: Path, run: Path) -> list[str]:
    return [sys.executable, "-m", "pipeline.cli", "annotate", "--dataset", "folder", "--root", str(data),
            "--run-dir", str(run), "--no-finetune"]  # fine-tuning stops on a time budget


def _wait_until_started(proc: subprocess.Popen, log: Path, timeout: float = 120) -> bool:
    """Wait for the command's first log line (imports done, run directory locked); False if it never came."""
    deadline = time.perf_counter() + timeout
    while time.perf_counter() < deadline:
        if STARTED.search(log.read_text(errors="replace")):
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.02)
    return False


def _start(data: Path, run: Path, log: Path) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    env.pop("SYNCPOSE_FAULT", None)
    with open(log, "wb") as out:  # the child keeps its own descriptor
        return subprocess.Popen(_command(data, run), cwd=REPO, env=env, stdout=out, stderr=subprocess.STDOUT)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two 8-frame 160x120 synthetic sequences (as `syncpose synth --family easy --count 2 ...` writes)."""
    from stages.synth import family_config, write_sequences

    root = tmp_path_factory.mktemp("random_kill") / "data"
    write_sequences(root, 2, family_config("easy", num_frames=8, width=160, height=120), seed=0, prefix="easy")
    return root


@pytest.mark.parametrize("kills", [KILLS, pytest.param(KILLS + 2, marks=pytest.mark.slow)])
def test_random_kills_then_a_rerun_match_an_uninterrupted_run(dataset: Path, tmp_path: Path, kills: int) -> None:
    # two run directories at the same depth, so relative paths in the exports compare equal
    clean, killed = tmp_path / "clean" / "run", tmp_path / "killed" / "run"
    proc = _start(dataset, clean, tmp_path / "clean.log")
    assert _wait_until_started(proc, tmp_path / "clean.log"), f"no line matching {STARTED.pattern!r} in the log"
    started = time.perf_counter()
    expected_code = proc.wait(timeout=300)
    duration = time.perf_counter() - started  # of the work, from the first log line to the end
    assert expected_code in (0, 1), (tmp_path / "clean.log").read_text()[-4000:]
    expected = snapshot(clean)
    assert any(rel.startswith("manifests/") for rel in expected)

    rng = random.Random(SEED)
    moments = sorted(rng.uniform(0.0, duration) for _ in range(kills))
    history = []
    for k, (moment, previous) in enumerate(zip(moments, [0.0, *moments])):
        delay = moment - previous
        log = tmp_path / f"kill{k}.log"
        proc = _start(dataset, killed, log)
        _wait_until_started(proc, log)
        try:
            code = proc.wait(timeout=delay)  # it finished before its moment came: nothing to kill
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGKILL)
            code = proc.wait(timeout=60)
        history.append((round(delay, 2), code))
        if code not in (-signal.SIGKILL, expected_code):
            pytest.fail(f"run {k} ended with {code} (history {history}):\n{log.read_text()[-4000:]}")
    assert any(code == -signal.SIGKILL for _, code in history), f"no kill landed: {history}"

    proc = _start(dataset, killed, tmp_path / "final.log")
    code = proc.wait(timeout=300)
    assert code == expected_code, (history, (tmp_path / "final.log").read_text()[-4000:])
    diff = differences(snapshot(killed), expected)
    where = f"after kills at {history} (delay s, exit code; work {duration:.1f} s)"
    assert not diff, f"{where}:\n" + "\n".join(diff[:20])
    assert not temporaries(killed), temporaries(killed)
