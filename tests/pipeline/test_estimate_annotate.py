"""`annotate` with the estimator stages on small rendered sequences: every frame posed and scored; bad
sequences get a clear outcome of their own; SIGKILL in any estimator stage, then rerun, equals a clean run."""

from __future__ import annotations

import re
import shutil
import signal
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from manifests import column_to_matrices, read_manifest
from stages.synth import family_config, write_sequence

from .helpers import cli, cli_subprocess, manifest_tables

LABEL = "rootsift-pass0"


def _truncate_lists(folder: Path, keep: int) -> None:
    for name in ("rgb.txt", "depth.txt", "associated.txt"):
        lines = (folder / name).read_text().splitlines()
        body = [line for line in lines if line and not line.startswith("#")]
        (folder / name).write_text("\n".join([line for line in lines if line.startswith("#")] + body[:keep]) + "\n")


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """easy (14 frames) + the bad cases: no valid depth, identical frames, 1 frame, 2 frames."""
    root = tmp_path_factory.mktemp("estimate") / "data"
    easy = write_sequence(root / "easy", family_config("easy", num_frames=14, width=320, height=240), 21)
    no_depth = _copy(easy, root / "no_depth")
    for png in (no_depth / "depth").glob("*.png"):
        import cv2

        cv2.imwrite(str(png), np.zeros((240, 320), np.uint16))
    identical = _copy(easy, root / "identical")
    rgb, depth = sorted((identical / "rgb").glob("*.png")), sorted((identical / "depth").glob("*.png"))
    for path in rgb[1:]:
        shutil.copyfile(rgb[0], path)
    for path in depth[1:]:
        shutil.copyfile(depth[0], path)
    _truncate_lists(_copy(easy, root / "one_frame"), 1)
    _truncate_lists(_copy(easy, root / "two_frames"), 2)
    (root / "dataset_list_training.txt").write_text("easy\nno_depth\nidentical\none_frame\ntwo_frames\n")
    return root


def _comparable(tables: dict[str, pa.Table]) -> dict[str, pa.Table]:
    """Drop what legitimately differs between two runs: run times and the absolute store folder."""
    out = {}
    for name, table in tables.items():
        drop = [c for c in ("runtime_s", "store", "trajectory") if c in table.column_names]
        out[name] = table.drop_columns(drop)
    return out


def _annotate_args(dataset: Path, run: Path) -> tuple:
    return ("annotate", "--dataset", "folder", "--root", dataset, "--run-dir", run, "--formats", "tum,colmap",
            "--no-finetune")


@pytest.fixture(scope="module")
def clean_run(dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str, dict[str, pa.Table]]:
    """One uninterrupted run in a process of its own, like the killed ones (same thread settings, so the
    same floating-point results to the last bit): its folder, its log and its comparable manifests."""
    run = tmp_path_factory.mktemp("estimate_run") / "run"
    result = cli_subprocess(*_annotate_args(dataset, run), timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    return run, result.stdout + result.stderr, _comparable(manifest_tables(run))


@pytest.fixture(scope="module")
def annotated(clean_run: tuple[Path, str, dict[str, pa.Table]]) -> tuple[Path, str]:
    return clean_run[0], clean_run[1]


def _quality(run: Path, sequence: str) -> dict:
    return read_manifest(run / "manifests" / "quality" / LABEL / f"{sequence}.parquet", "quality").to_pylist()[0]


def test_every_frame_is_posed_and_the_easy_sequence_succeeds(annotated: tuple[Path, str]) -> None:
    run, out = annotated
    for sequence, n in (("easy", 14), ("no_depth", 14), ("identical", 14), ("one_frame", 1), ("two_frames", 2)):
        poses = read_manifest(run / "manifests" / "poses" / LABEL / f"{sequence}.parquet", "poses")
        assert poses.num_rows == n and poses.column("frame_index").to_pylist() == list(range(n))
        mats, valid = column_to_matrices(poses.column("world_from_cam"))
        assert valid.all() and np.isfinite(mats).all()
        assert (run / "exports" / LABEL / "tum" / f"{sequence}.txt").exists()
        assert (run / "exports" / LABEL / "tum" / f"{sequence}_runtime.txt").exists()
    report = {r["sequence"]: r for r in read_manifest(run / "reports" / f"{LABEL}.parquet", "evaluations").to_pylist()}
    assert report["easy"]["success"] and report["easy"]["ate_se3_cm"] < 2.0, report["easy"]
    assert not _quality(run, "easy")["likely_failed"]
    # 13 + 12 + 10 pairs (gaps 1, 2, 4), each aligned by both terms
    assert "with 70 dense odometry factors" in _quality(run, "easy")["refinement_reason"]
    assert "quality rootsift-pass0 easy: looks ok" in out


def test_bad_sequences_get_a_clear_outcome_of_their_own(annotated: tuple[Path, str]) -> None:
    run, _ = annotated
    no_depth = _quality(run, "no_depth")
    assert no_depth["likely_failed"] and no_depth["frames_interpolated"] == 14, no_depth
    poses = read_manifest(run / "manifests" / "poses" / LABEL / "no_depth.parquet", "poses")
    assert set(poses.column("pose_kind").to_pylist()) == {"interpolated"}
    assert max(poses.column("confidence").to_pylist()) == 0.0
    identical = read_manifest(run / "manifests" / "poses" / LABEL / "identical.parquet", "poses")
    mats, _ = column_to_matrices(identical.column("world_from_cam"))
    assert np.abs(mats - mats[:1]).max() < 0.01  # a camera that never moved
    assert not _quality(run, "one_frame")["likely_failed"]
    assert not _quality(run, "two_frames")["likely_failed"]


def test_a_corrupt_features_file_fails_only_its_sequence(annotated: tuple[Path, str], tmp_path: Path) -> None:
    run = tmp_path / "run"
    shutil.copytree(annotated[0], run)
    store = run / "artifacts" / "features" / LABEL / "easy"
    # The copied manifests name the original store folder: point them at the copy by re-running features
    # for the copy is what a user would do; here we corrupt the store the manifest names.
    features = read_manifest(run / "manifests" / "features" / LABEL / "easy.parquet", "features")
    target = Path(features.column("store")[0].as_py())
    backup = target.with_name("backup")
    shutil.copytree(target, backup)
    try:
        (target / "descriptors.f16").write_bytes(b"\0" * 10)
        code, out = cli("match", "--run-dir", run, "--force")
        assert code == 1, out
        assert "descriptors.f16: feature file is 10 bytes" in out and "match/rootsift-pass0/easy" in out
        assert "match: 4 written, 0 skipped, 1 failed" in out
    finally:
        shutil.rmtree(target)
        shutil.move(backup, target)
    assert store.exists()


def test_pairs_the_sync_stage_does_not_match_again_keep_their_matches(dataset: Path, annotated: tuple[Path, str],
                                                                      tmp_path: Path) -> None:
    """With GART off no pair is matched again: the sync stage's pairs must carry the match stage's inlier
    matches, or the refine stage would build its tracks from nothing."""
    run = tmp_path / "run"
    shutil.copytree(annotated[0], run)
    code, out = cli("annotate", "--dataset", "folder", "--root", dataset, "--run-dir", run, "--sequences", "easy",
                    "--no-finetune", "--from", "sync", "--until", "refine", "--set", "sync.gart_schedule=[]")
    assert code == 0, out
    pairs = run / "manifests" / "pairs" / LABEL
    matched = {(r["i"], r["j"]): r for r in read_manifest(pairs / "match" / "easy.parquet", "pairs").to_pylist()}
    synced = read_manifest(pairs / "sync" / "easy.parquet", "pairs").to_pylist()
    accepted = [r for r in synced if r["accepted"]]
    assert accepted and all(r["match_count"] == matched[r["i"], r["j"]]["match_count"] > 0 for r in accepted)
    assert _quality(run, "easy")["refinement"] != "none"


def test_refine_builds_its_tracks_from_the_match_stage_when_asked(dataset: Path, annotated: tuple[Path, str],
                                                                   tmp_path: Path) -> None:
    run = tmp_path / "run"
    shutil.copytree(annotated[0], run)
    code, out = cli("annotate", "--dataset", "folder", "--root", dataset, "--run-dir", run, "--sequences", "easy",
                    "--no-finetune", "--from", "refine", "--until", "refine", "--set", "refine.tracks=match")
    assert code == 0, out
    found = re.search(r"tracks of (\d+)/(\d+) pairs from the match stage", out)
    assert found, out
    swapped, total = map(int, found.groups())
    assert 0 < swapped <= total  # GART matched the window's pairs again, so their sets differ
    assert _quality(run, "easy")["refinement"] != "none"


@pytest.fixture(scope="module")
def subprocess_reference(clean_run: tuple[Path, str, dict[str, pa.Table]]) -> dict[str, pa.Table]:
    return clean_run[2]


# Units count across stages: ingest 1-5, features 6-10, match 11-15, sync 16-20, refine 21-25. One crash
# point in `make test` (a features unit before its work; test_random_kill lands kills anywhere else); the
# other three (match after its work, sync after its record, refine before its work) with `make test-slow`.
@pytest.mark.parametrize("fault", ["before-work@6", pytest.param("after-work@14", marks=pytest.mark.slow),
                                   pytest.param("after-record@18", marks=pytest.mark.slow),
                                   pytest.param("before-work@22", marks=pytest.mark.slow)])
def test_kill_in_an_estimator_stage_then_rerun_equals_a_clean_run(subprocess_reference: dict[str, pa.Table],
                                                                   dataset: Path, tmp_path: Path, fault: str) -> None:
    reference = subprocess_reference
    run = tmp_path / "run"
    args = _annotate_args(dataset, run)
    killed = cli_subprocess(*args, env={"SYNCPOSE_FAULT": fault}, timeout=600)
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    resumed = cli_subprocess(*args, timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    got = _comparable(manifest_tables(run))
    assert sorted(got) == sorted(reference)
    for name, table in reference.items():
        assert got[name].equals(table), name
    assert not list(run.rglob(".*.tmp"))
