"""Stale results, missing estimates, vanished sequences and unreadable inputs are handled per sequence."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from manifests import read_manifest
from pipeline.lock import RunDirLock

from .helpers import cli, make_dataset


@pytest.fixture
def ingested(tmp_path: Path) -> tuple[Path, Path]:
    data, run = make_dataset(tmp_path / "data"), tmp_path / "run"
    assert cli("ingest", "--dataset", "folder", "--root", data, "--run-dir", run)[0] == 0
    assert cli("export", "--run-dir", run, "--format", "tum", "--source", "gt")[0] == 0
    return data, run


def _report(run: Path, label: str) -> dict[str, dict]:
    rows = read_manifest(run / "reports" / f"{label}.parquet", "evaluations").to_pylist()
    return {r["sequence"]: r for r in rows}


def test_a_failed_reevaluation_replaces_the_old_result(ingested: tuple[Path, Path], tmp_path: Path) -> None:
    _, run = ingested
    folder = tmp_path / "traj"
    folder.mkdir()
    for name in ("seq_a", "seq_b", "seq_c"):
        (folder / f"{name}.txt").write_text((run / "exports/gt/tum" / f"{name}.txt").read_text())
    assert cli("evaluate", "--run-dir", run, "--trajectory", folder, "--label", "mine")[0] == 0
    assert _report(run, "mine")["seq_b"]["success"]
    broken = folder / "seq_b.txt"
    lines = broken.read_text().splitlines()
    broken.write_text("\n".join([lines[0], lines[0], *lines[1:]]) + "\n")  # a repeated timestamp
    code, out = cli("evaluate", "--run-dir", run, "--trajectory", folder, "--label", "mine")
    assert code == 1, out
    row = _report(run, "mine")["seq_b"]
    assert not row["success"] and str(broken) in row["error"] and "strictly increasing" in row["error"]
    assert _report(run, "mine")["seq_a"]["success"]


def test_a_sequence_without_an_estimate_counts_as_a_failure(ingested: tuple[Path, Path], tmp_path: Path) -> None:
    _, run = ingested
    folder = tmp_path / "traj"
    folder.mkdir()
    (folder / "seq_a.txt").write_text((run / "exports/gt/tum/seq_a.txt").read_text())
    code, out = cli("evaluate", "--run-dir", run, "--trajectory", folder, "--label", "partial")
    assert code == 0, out
    report = _report(run, "partial")
    assert sorted(report) == ["seq_a", "seq_b", "seq_c"]
    assert report["seq_a"]["success"] and not report["seq_b"]["success"]
    assert report["seq_b"]["error"] == "no estimated poses"
    assert "1/3 succeeded" in out


def test_sequences_gone_from_the_dataset_leave_the_manifests(ingested: tuple[Path, Path]) -> None:
    import shutil

    data, run = ingested
    shutil.rmtree(data / "seq_c")
    code, out = cli("ingest", "--dataset", "folder", "--root", data, "--run-dir", run)
    assert code == 0, out
    assert read_manifest(run / "manifests/sequences.parquet", "sequences")["name"].to_pylist() == ["seq_a", "seq_b"]
    assert not (run / "manifests/frames/seq_c.parquet").exists()
    assert "seq_c" not in cli("status", "--run-dir", run)[1]


def test_an_unreadable_input_manifest_fails_only_its_sequence(ingested: tuple[Path, Path], tmp_path: Path) -> None:
    _, run = ingested
    frames = run / "manifests/frames/seq_b.parquet"
    frames.write_bytes(frames.read_bytes()[:200])
    code, out = cli("export", "--run-dir", run, "--format", "scannet", "--source", "gt")
    assert code == 1
    assert "export: 2 written, 0 skipped, 1 failed" in out and f"{frames}: not a readable Parquet file" in out
    assert (run / "exports/gt/scannet/seq_a/pose/0.txt").exists()


def test_an_image_rewritten_in_place_makes_ingest_run_again(ingested: tuple[Path, Path]) -> None:
    data, run = ingested
    image = sorted((data / "seq_a" / "rgb").glob("*.png"))[2]
    cv2.imwrite(str(image), np.zeros((10, 10, 3), np.uint8))
    code, out = cli("ingest", "--dataset", "folder", "--root", data, "--run-dir", run)
    assert code == 1 and "ingest: 0 written, 2 skipped, 1 failed" in out
    assert f"{image.name} is 10x10" in out


def test_a_busy_run_directory_is_refused_and_leftovers_are_cleaned(ingested: tuple[Path, Path]) -> None:
    data, run = ingested
    lock = RunDirLock(run)
    lock.acquire()
    try:
        code, out = cli("ingest", "--dataset", "folder", "--root", data, "--run-dir", run)
        assert code == 2 and "another syncpose command" in out
    finally:
        lock.release()
    leftovers = [run / "exports/gt/tum/.seq_a.txt.x1y2.tmp", run / "exports/gt/.colmap.ab12.tmp", run / ".sparse.zz.old"]
    leftovers[0].write_text("half")
    leftovers[1].mkdir()
    (leftovers[1] / "images.bin").write_bytes(b"half")
    leftovers[2].mkdir()
    code, out = cli("ingest", "--dataset", "folder", "--root", data, "--run-dir", run)
    assert code == 0 and "removed 3 temporary files" in out
    assert not any(p.exists() for p in leftovers)


def test_typos_and_wrong_paths_are_usage_errors(ingested: tuple[Path, Path], tmp_path: Path) -> None:
    data, run = ingested
    a_file = tmp_path / "afile.txt"
    a_file.write_text("x")
    cases = [
        (("export", "--run-dir", run, "--format", "tum", "--source", "gt", "--sequences", "nope"), "unknown sequence(s) nope"),
        (("export", "--run-dir", run, "--poses", "bogus-pass1"), "no such poses label"),
        (("export", "--run-dir", run, "--source", "gt", "--out", a_file), "--out is a file"),
        (("evaluate", "--run-dir", run, "--trajectory", run / "exports/gt/tum/seq_a.txt", "--sequence", "seq_A"), "not an ingested sequence"),
        (("synth", "--out", a_file), "--out is a file"),
        (("synth", "--out", tmp_path / "s", "--prefix", "../escape"), "--prefix"),
        (("synth", "--out", tmp_path / "s", "--suite", "--family", "low_texture"), "--suite writes every family"),
        (("export", "--run-dir", run, "--dataset", "tum", "--source", "gt"), "holds a 'folder' run"),
        (("ingest", "--dataset", "folder", "--root", tmp_path, "--run-dir", run), "was made from"),
    ]
    for args, message in cases:
        code, out = cli(*args)
        assert code == 2 and message in out, (args, out)
    assert not (tmp_path / "escape_00").exists()


def test_a_failed_first_ingest_saves_no_configuration(tmp_path: Path) -> None:
    run = tmp_path / "run"
    assert cli("ingest", "--dataset", "tum", "--root", tmp_path / "typo", "--run-dir", run)[0] == 2
    assert not (run / "config.json").exists()
    data = make_dataset(tmp_path / "data")
    assert cli("ingest", "--dataset", "folder", "--root", data, "--run-dir", run)[0] == 0


def test_status_marks_downstream_work_stale_when_ingest_is(ingested: tuple[Path, Path]) -> None:
    data, run = ingested
    gt = data / "seq_a" / "groundtruth.txt"
    gt.write_text(gt.read_text() + "\n")
    out = cli("status", "--run-dir", run)[1]
    row = next(line for line in out.splitlines() if "seq_a" in line)
    cells = [c.strip() for c in row.split("│")[2:-1]]
    assert cells == ["stale", "stale: ingest is stale"]  # ingest, and the export made from its old manifest


def test_a_run_directory_inside_the_root_is_not_a_sequence(tmp_path: Path) -> None:
    data = make_dataset(tmp_path / "data")
    code, out = cli("ingest", "--dataset", "folder", "--root", data, "--run-dir", data / "runs" / "mine")
    assert code == 0, out
    names = read_manifest(data / "runs/mine/manifests/sequences.parquet", "sequences")["name"].to_pylist()
    assert names == ["seq_a", "seq_b", "seq_c"]


def test_export_cleans_leftovers_of_a_killed_export_in_its_out_folder(ingested: tuple[Path, Path], tmp_path: Path) -> None:
    _, run = ingested
    out = tmp_path / "elsewhere"
    leftover = out / "seq_a" / ".pose.829wa6gu.tmp"
    leftover.mkdir(parents=True)
    (leftover / ".21.txt.abc.tmp").write_text("half")
    code, log = cli("export", "--run-dir", run, "--format", "scannet", "--source", "gt", "--out", out)
    assert code == 0, log
    assert not leftover.exists() and (out / "seq_a" / "pose" / "0.txt").exists()


def test_status_lists_a_new_sequence_as_pending(ingested: tuple[Path, Path]) -> None:
    from tests.ingest.fake_eth3d import write_eth3d_sequence

    data, run = ingested
    write_eth3d_sequence(data, "seq_d", num_frames=3)
    out = cli("status", "--run-dir", run)[1]
    row = next(line for line in out.splitlines() if "seq_d" in line)
    assert [c.strip() for c in row.split("│")[2:-1]][0] == "pending"


def test_export_warns_when_the_dataset_changed_since_ingest(ingested: tuple[Path, Path]) -> None:
    import shutil

    data, run = ingested
    gt = data / "seq_a" / "groundtruth.txt"
    gt.write_text(gt.read_text() + "\n")
    shutil.rmtree(data / "seq_c")
    code, out = cli("export", "--run-dir", run, "--format", "tum", "--source", "gt")
    assert code == 0
    assert "the data of seq_a changed since it was ingested" in out and "seq_c no longer in" in out
