"""The runner: skip what is done, re-run what changed or failed, record failures, never lose work."""

from __future__ import annotations

import json
from pathlib import Path


from manifests import read_manifest

from .helpers import cli, fix_depth, make_dataset


def _ingest(data: Path, run: Path, *extra: str) -> tuple[int, str]:
    return cli("ingest", "--dataset", "folder", "--root", data, "--run-dir", run, *extra)


def test_one_bad_sequence_is_recorded_and_the_others_finish(tmp_path: Path) -> None:
    data, run = make_dataset(tmp_path / "data", bad="seq_b"), tmp_path / "run"
    code, out = _ingest(data, run)
    assert code == 1, out
    table = read_manifest(run / "manifests" / "sequences.parquet", "sequences")
    rows = {r["name"]: r for r in table.to_pylist()}
    assert [rows[n]["status"] for n in ("seq_a", "seq_b", "seq_c")] == ["ok", "failed", "ok"]
    assert "depth" in rows["seq_b"]["error"] and "8-bit" in rows["seq_b"]["error"]
    assert str(data / "seq_b" / "depth") in rows["seq_b"]["error"], "the error must name the file"
    assert (run / "manifests" / "frames" / "seq_a.parquet").exists()
    assert not (run / "manifests" / "frames" / "seq_b.parquet").exists()
    assert read_manifest(run / "manifests" / "frames" / "seq_c.parquet", "frames").num_rows == 7
    record = json.loads((run / "state" / "ingest" / "seq_b.json").read_text())
    assert record["status"] == "failed" and "8-bit" in record["error"]


def test_rerun_skips_done_units_and_retries_fixed_failures(tmp_path: Path) -> None:
    data, run = make_dataset(tmp_path / "data", bad="seq_b"), tmp_path / "run"
    assert _ingest(data, run)[0] == 1
    mtime = (run / "manifests" / "frames" / "seq_a.parquet").stat().st_mtime_ns
    code, out = _ingest(data, run)
    assert code == 1 and "Skipping ingest/seq_a: nothing changed" in out
    assert (run / "manifests" / "frames" / "seq_a.parquet").stat().st_mtime_ns == mtime
    fix_depth(data / "seq_b")
    code, out = _ingest(data, run)
    assert code == 0, out
    assert "ingest: 1 written, 2 skipped, 0 failed" in out
    statuses = read_manifest(run / "manifests" / "sequences.parquet", "sequences")["status"].to_pylist()
    assert statuses == ["ok", "ok", "ok"]


def test_changed_input_makes_a_unit_stale_and_force_reruns_all(tmp_path: Path) -> None:
    data, run = make_dataset(tmp_path / "data"), tmp_path / "run"
    assert _ingest(data, run)[0] == 0
    gt = data / "seq_c" / "groundtruth.txt"
    gt.write_text(gt.read_text())  # same content, new mtime: the fingerprint is cheap by design
    code, out = _ingest(data, run)
    assert code == 0 and "ingest: 1 written, 2 skipped, 0 failed" in out
    code, out = _ingest(data, run, "--force")
    assert code == 0 and "ingest: 3 written, 0 skipped, 0 failed" in out


def test_dry_run_writes_nothing(tmp_path: Path) -> None:
    data, run = make_dataset(tmp_path / "data"), tmp_path / "run"
    code, out = _ingest(data, run, "--dry-run")
    assert code == 0 and "Would run ingest/seq_a" in out
    assert not (run / "manifests").exists() and not (run / "state").exists()


def test_sequences_option_restricts_the_run(tmp_path: Path) -> None:
    data, run = make_dataset(tmp_path / "data"), tmp_path / "run"
    assert _ingest(data, run, "--sequences", "seq_c,seq_a")[0] == 0
    names = read_manifest(run / "manifests" / "sequences.parquet", "sequences")["name"].to_pylist()
    assert names == ["seq_a", "seq_c"]
    code, out = _ingest(data, run, "--sequences", "nope")
    assert code == 2 and "nope" in out


def test_status_shows_done_failed_stale_and_pending(tmp_path: Path) -> None:
    data, run = make_dataset(tmp_path / "data", bad="seq_b"), tmp_path / "run"
    _ingest(data, run)
    gt = data / "seq_a" / "groundtruth.txt"
    gt.write_text(gt.read_text() + "\n")
    (run / "state" / "ingest" / "seq_c.json").unlink()
    code, out = cli("status", "--run-dir", run)
    assert code == 0, out
    cells = {line.split()[1]: line.split()[3] for line in out.splitlines() if line.startswith("│ seq_")}
    assert cells == {"seq_a": "stale", "seq_b": "failed:", "seq_c": "pending"}
    assert "8-bit" in out


def test_missing_root_and_missing_run_dir_are_usage_errors(tmp_path: Path) -> None:
    code, out = _ingest(tmp_path / "absent", tmp_path / "run")
    assert code == 2 and str(tmp_path / "absent") in out
    code, out = cli("status", "--run-dir", tmp_path / "nothing")
    assert code == 2 and "no run configuration" in out
