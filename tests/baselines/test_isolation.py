"""run_isolated: a baseline in its own process; crashes, hangs and partial results become recorded failures."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from stages.baselines import FAILED, OK, SKIPPED, BaselineConfig, run_isolated
from stages.baselines import registry

FAULTY = "tests.baselines.faulty"
ROOT = Path(__file__).resolve().parents[2]


def _run(method: str, frames: Path, tmp_path: Path, limit: float = 60.0):
    return run_isolated(method, frames, tmp_path / "result.npz", BaselineConfig(num_threads=1), limit,
                        expected_frames=12)


def test_a_method_that_hangs_is_killed_at_its_limit(small_sequence: Path, tmp_path: Path) -> None:
    start = time.perf_counter()
    run = _run(f"{FAULTY}:hang", small_sequence, tmp_path, limit=4.0)
    assert run.status == FAILED and run.reason == "timed out after 4 s (killed)"
    assert run.details["timed_out"] and time.perf_counter() - start < 20
    assert run.result is None


def test_a_method_that_segfaults_is_recorded(small_sequence: Path, tmp_path: Path) -> None:
    run = _run(f"{FAULTY}:segfault", small_sequence, tmp_path)
    assert run.status == FAILED and run.reason.startswith("crashed: killed by SIGSEGV")
    assert run.log_path is not None and run.log_path.exists()


@pytest.mark.parametrize("name, status, reason", [
    ("partial", FAILED, "partial result: 6 poses for 12 frames"),
    ("nothing", FAILED, "no frame posed"),
    ("error", FAILED, "no model could be reconstructed"),
    ("unavailable", SKIPPED, "install with pip install syncpose[faulty]"),
])
def test_failures_are_recorded_with_their_reason(name: str, status: str, reason: str, small_sequence: Path,
                                                 tmp_path: Path) -> None:
    run = _run(f"{FAULTY}:{name}", small_sequence, tmp_path)
    assert run.status == status and reason in run.reason


def test_a_result_comes_back_through_the_file(small_sequence: Path, tmp_path: Path) -> None:
    run = _run(f"{FAULTY}:identity", small_sequence, tmp_path)
    assert run.status == OK and run.reason is None and run.result.num_posed == 12
    assert run.result.info == {"registered": 12} and run.result.runtime_s == pytest.approx(0.01)


def test_unknown_and_missing_methods_are_not_exceptions(small_sequence: Path, tmp_path: Path, monkeypatch) -> None:
    assert "unknown baseline method" in _run("nope", small_sequence, tmp_path).reason
    real = registry.importlib.util.find_spec
    monkeypatch.setattr(registry.importlib.util, "find_spec",
                        lambda name, *a: None if name == "pyorbslam3" else real(name, *a))
    run = _run("orbslam3", small_sequence, tmp_path)
    assert run.status == SKIPPED and run.reason.startswith("skipped: install with pip install syncpose[orbslam3]")


def test_the_core_never_imports_the_gpl_extra() -> None:
    code = ("import sys, stages.baselines, stages.baselines.orbslam3, pipeline.steps, pipeline.cli; "
            "assert 'pyorbslam3' not in sys.modules, 'pyorbslam3 imported'; "
            "assert 'matplotlib' not in sys.modules, 'matplotlib imported'")
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True, timeout=120)
