"""SIGKILL at chosen points of a run, then rerun: same outputs as an uninterrupted run, no duplicates."""

from __future__ import annotations

import signal
from pathlib import Path

import pyarrow.compute as pc
import pytest

from .helpers import cli_subprocess, make_dataset, manifest_tables

FAULTS = ["before-work@1", "before-work@2", "after-work@2", "after-record@2", "before-finish@1"]


def _annotate(data: Path, run: Path, fault: str | None = None):
    env = {"SYNCPOSE_FAULT": fault} if fault else None
    return cli_subprocess("ingest", "--dataset", "folder", "--root", data, "--run-dir", run, env=env)


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    base = tmp_path_factory.mktemp("kill")
    data = make_dataset(base / "data", bad="seq_b")
    run = base / "reference"
    result = _annotate(data, run)
    assert result.returncode == 1, result.stderr  # seq_b is bad on purpose
    return data, manifest_tables(run)


@pytest.mark.parametrize("fault", FAULTS)
def test_kill_then_rerun_matches_uninterrupted_run(reference: tuple[Path, dict], tmp_path: Path, fault: str) -> None:
    data, expected = reference
    run = tmp_path / "run"
    killed = _annotate(data, run, fault)
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    resumed = _annotate(data, run)
    assert resumed.returncode == 1, resumed.stderr
    got = manifest_tables(run)
    assert sorted(got) == sorted(expected)
    for name, table in expected.items():
        assert got[name].equals(table), name
    sequences = got["manifests/sequences.parquet"]
    assert len(pc.unique(sequences["name"])) == sequences.num_rows == 3
    assert not list(run.rglob(".*.tmp")), "temporary files of the killed write must be cleaned up"
    if fault.startswith("after-record"):
        assert "Skipping ingest/seq_a: nothing changed" in resumed.stderr


def _tree_bytes(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _export_and_evaluate(data: Path, run: Path, kill: str | None = None) -> None:
    assert _annotate(data, run).returncode == 1  # seq_b stays bad: the others go on
    export = ["export", "--run-dir", run, "--format", "colmap", "--source", "gt"]
    evaluate = ["evaluate", "--run-dir", run, "--source", "gt"]
    if kill:
        assert cli_subprocess(*export, env={"SYNCPOSE_FAULT": kill}).returncode == -signal.SIGKILL
        assert cli_subprocess(*evaluate, env={"SYNCPOSE_FAULT": kill}).returncode == -signal.SIGKILL
    assert cli_subprocess(*export).returncode == 0
    assert cli_subprocess(*evaluate).returncode == 0


@pytest.fixture(scope="module")
def clean_export(reference: tuple[Path, dict], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One uninterrupted ingest + export + evaluate, compared with each killed one (same depth of folders)."""
    run = tmp_path_factory.mktemp("export_clean") / "run"
    _export_and_evaluate(reference[0], run)
    return run


# After a unit's work in `make test`; before the command finishes (its units all recorded) with
# `make test-slow` (the ingest kills above cover that point for the shared runner code).
@pytest.mark.parametrize("fault", ["after-work@1", pytest.param("before-finish@1", marks=pytest.mark.slow)])
def test_kill_during_export_and_evaluate_then_rerun(reference: tuple[Path, dict], clean_export: Path, tmp_path: Path,
                                                    fault: str) -> None:
    data, _ = reference
    killed_run = tmp_path / "run"
    _export_and_evaluate(data, killed_run, fault)
    runs = {"clean": clean_export, "killed": killed_run}
    assert _tree_bytes(runs["killed"] / "exports") == _tree_bytes(runs["clean"] / "exports")
    clean, killed = manifest_tables(runs["clean"]), manifest_tables(runs["killed"])
    assert sorted(clean) == sorted(killed)
    for name in clean:
        if name.startswith(("reports/", "manifests/evaluations")):
            assert killed[name].drop_columns(["trajectory"]).equals(clean[name].drop_columns(["trajectory"])), name
    report = {r["sequence"]: r for r in killed["reports/gt.parquet"].to_pylist()}
    assert sorted(report) == ["seq_a", "seq_b", "seq_c"]  # seq_b failed ingest: scored as a failure
    assert report["seq_b"]["error"].startswith("ingest failed:") and not report["seq_b"]["success"]
