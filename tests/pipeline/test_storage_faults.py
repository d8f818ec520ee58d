"""Full disks, read-only run directories, unreadable datasets and paths blocked by a file or a folder.

A storage fault stops the command with exit 2 and a message naming the path; what was there before is
intact, nothing half-written is left, and the rerun once the fault is gone ends as an uninterrupted run.
The faults are simulated at the OS boundary (see ``faultfs``): these tests run as root, where permission
bits stop nothing.
"""

from __future__ import annotations

import errno
import os
import re
import shutil
from pathlib import Path

import pytest

from manifests import read_manifest

from .faultfs import FullDisk, ReadOnlyTree, UnreadableFolder
from .helpers import cli, make_dataset
from .run_outputs import differences, snapshot, temporaries

ALL = ("manifests", "exports", "reports", "state", "config.json")


def _ingest(data: Path, run: Path, *extra: str) -> tuple[int, str]:
    return cli("ingest", "--dataset", "folder", "--root", data, "--run-dir", run, *extra)


def _export(run: Path, fmt: str, *extra: str) -> tuple[int, str]:
    return cli("export", "--run-dir", run, "--format", fmt, "--source", "gt", *extra)


def _change_calibration(data: Path) -> None:
    """New intrinsics for every sequence: every ingest unit is stale and writes different manifests."""
    for folder in sorted(p for p in data.iterdir() if p.is_dir()):
        (folder / "calibration.txt").write_text("22.0 23.0 15.5 11.5\n")


def _everything(run: Path) -> dict[str, str | bytes]:
    """Outputs, completion records and the configuration: 'nothing changed' compares all of them."""
    return {**snapshot(run, ("manifests", "exports", "reports", "state")),
            **({"config.json": (run / "config.json").read_bytes()} if (run / "config.json").exists() else {})}


def _assert_old_or_new(run: Path, old: dict[str, str | bytes], new: dict[str, str | bytes]) -> None:
    """After a fault: every output is its previous version or its complete new one, nothing in between."""
    now = snapshot(run)
    for rel, content in now.items():
        assert content in (old.get(rel), new.get(rel)), f"{rel} is neither the previous nor the new version"
    assert not temporaries(run), temporaries(run)
    for rel in now:
        if rel.startswith("manifests/") and rel.endswith(".parquet"):
            kind = "sequences" if rel in ("manifests/sequences.parquet",) else rel.split("/")[1]
            read_manifest(run / rel, kind)  # a valid manifest, not half of one


def _target_of(temporary: Path) -> Path:
    """The path an atomic write's temporary (``.<name>.<random>.tmp``, a file or a folder on the way)
    was going to become."""
    return Path(*(re.sub(r"^\.(.+)\.[^.]+\.tmp$", r"\1", part) for part in temporary.parts))


@pytest.fixture
def dataset(tmp_path: Path) -> Path:
    return make_dataset(tmp_path / "data")


@pytest.fixture
def ingested(dataset: Path, tmp_path: Path) -> tuple[Path, Path]:
    run = tmp_path / "run"
    assert _ingest(dataset, run)[0] == 0
    return dataset, run


# --- the disk fills up -------------------------------------------------------------------------------


def test_disk_full_at_any_write_of_an_ingest(ingested: tuple[Path, Path], tmp_path: Path,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    """Each write of a re-ingest in turn meets a full disk: exit 2 naming the file, old-or-new outputs,
    and after space is freed the rerun gives what an uninterrupted run gives."""
    data, base = ingested
    old = snapshot(base)
    _change_calibration(data)
    reference = tmp_path / "ref"
    assert _ingest(data, reference)[0] == 0
    new = snapshot(reference)

    probe = tmp_path / "probe"
    shutil.copytree(base, probe)
    with monkeypatch.context() as patch:
        counter = FullDisk(patch, probe, after=10**9)
        assert _ingest(data, probe)[0] == 0
    writes = counter.count
    assert writes >= 10  # 3 x (frames, row, record), sequences.parquet, config.json
    for k in range(1, writes + 1):
        run = tmp_path / f"k{k:02d}"
        shutil.copytree(base, run)
        with monkeypatch.context() as patch:
            disk = FullDisk(patch, run, after=k)
            code, out = _ingest(data, run)
            assert code == 2, (k, out)
            assert disk.hit, k
            assert f"{_target_of(disk.hit[0])}: cannot write: the disk is full" in out, (k, out)
            assert "free some space" in out
            _assert_old_or_new(run, old, new)
            disk.free()
            code, out = _ingest(data, run)
        assert code == 0, (k, out)
        assert not differences(snapshot(run), new), (k, differences(snapshot(run), new))
        shutil.rmtree(run)


def test_disk_full_on_a_first_run(dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    reference = tmp_path / "ref"
    assert _ingest(dataset, reference)[0] == 0
    run = tmp_path / "run"
    with monkeypatch.context() as patch:
        disk = FullDisk(patch, run, after=5)
        code, out = _ingest(dataset, run)
        assert code == 2 and "the disk is full" in out, out
        assert "ingest stopped:" in out
        assert not (run / "manifests/sequences.parquet").exists() and not temporaries(run)
        disk.free()
    assert _ingest(dataset, run)[0] == 0
    assert not differences(snapshot(run), snapshot(reference))


def test_a_failing_fsync_is_a_full_disk_too(ingested: tuple[Path, Path], monkeypatch: pytest.MonkeyPatch) -> None:
    data, run = ingested
    before = _everything(run)
    with monkeypatch.context() as patch:
        FullDisk(patch, run, after=1, at="fsync")
        code, out = _ingest(data, run, "--force")
    assert code == 2 and f"{run / 'config.json'}: cannot write: the disk is full" in out, out  # written first
    assert _everything(run) == before and not temporaries(run)


@pytest.mark.parametrize("fmt", ["tum", "nerfstudio", "scannet"])
def test_disk_full_during_an_export(ingested: tuple[Path, Path], tmp_path: Path, fmt: str,
                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """A re-export meets a full disk early, halfway and at its last write: exit 2 naming the file, every
    exported file its previous or its new version; the rerun gives what an uninterrupted export gives."""
    data, base = ingested
    assert _export(base, fmt)[0] == 0
    previous = snapshot(base, ("exports",))
    _change_calibration(data)
    assert _ingest(data, base)[0] == 0  # the export is now stale
    reference = tmp_path / "ref"
    assert _ingest(data, reference)[0] == 0 and _export(reference, fmt)[0] == 0
    new = snapshot(reference)

    probe = tmp_path / "probe"
    shutil.copytree(base, probe)
    with monkeypatch.context() as patch:
        counter = FullDisk(patch, probe / "exports", after=10**9)
        assert _export(probe, fmt)[0] == 0
    for k in sorted({1, counter.count // 2, counter.count}):
        run = tmp_path / f"k{k:03d}"
        shutil.copytree(base, run)
        with monkeypatch.context() as patch:
            disk = FullDisk(patch, run / "exports", after=k)
            code, out = _export(run, fmt)
            assert code == 2, (k, out)
            assert f"{_target_of(disk.hit[0])}: cannot write: the disk is full" in out, (k, out)
            for rel, content in snapshot(run, ("exports",)).items():
                assert content in (previous.get(rel), new.get(rel)), (k, rel)
            assert not temporaries(run)
            disk.free()
            assert _export(run, fmt)[0] == 0
        assert not differences(snapshot(run), new), (k, differences(snapshot(run), new))


def test_disk_full_while_pycolmap_writes(ingested: tuple[Path, Path], monkeypatch: pytest.MonkeyPatch) -> None:
    """pycolmap reports no write errors: on a full disk it leaves short files (seen on a full tmpfs). The
    model is read back, so a short model is a full disk when the disk is full, else a failed unit."""
    import pycolmap

    from stages.export import colmap

    _, run = ingested
    assert _export(run, "colmap")[0] == 0
    before = snapshot(run, ("exports",))
    real_write = pycolmap.Reconstruction.write_binary

    def short_write(self: pycolmap.Reconstruction, path: str) -> None:
        real_write(self, path)
        for file in Path(path).iterdir():
            os.truncate(file, file.stat().st_size // 3)

    with monkeypatch.context() as patch:
        patch.setattr(pycolmap.Reconstruction, "write_binary", short_write)
        patch.setattr(colmap, "disk_is_full", lambda folder: True)
        code, out = _export(run, "colmap", "--force")
        assert code == 2, out
        assert f"{run}/exports/gt/colmap/seq_a/sparse/0: cannot write: the disk is full" in out
        assert snapshot(run, ("exports",)) == before and not temporaries(run)
        patch.setattr(colmap, "disk_is_full", lambda folder: False)
        code, out = _export(run, "colmap", "--force")
        assert code == 1 and "export: 0 written, 0 skipped, 3 failed" in out, out
        assert "sparse/0: the COLMAP model pycolmap wrote reads back" in out
        assert snapshot(run, ("exports",)) == before and not temporaries(run)
    assert _export(run, "colmap", "--force")[0] == 0
    assert snapshot(run, ("exports",)) == before


def test_disk_full_while_a_stage_writes_its_own_arrays(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The features stage writes its binary store with plain file writes, not through manifests.io: a full
    disk there stops the command the same way, names the store file, and its half-written store is removed."""
    from stages.synth import family_config, write_sequences

    data = tmp_path / "data"
    write_sequences(data, 1, family_config("easy", num_frames=8, width=160, height=120), seed=0, prefix="easy")
    annotate = ("annotate", "--dataset", "folder", "--root", data, "--until", "features", "--run-dir")
    reference = tmp_path / "ref"
    assert cli(*annotate, reference)[0] == 0
    if not (reference / "artifacts").is_dir():
        pytest.skip("annotate writes nothing below artifacts/ (no estimator stage)")
    run = tmp_path / "run"
    with monkeypatch.context() as patch:
        disk = FullDisk(patch, run / "artifacts", after=1)
        code, out = cli(*annotate, run)
        store = run / "artifacts" / "features" / "rootsift-pass0" / "easy_00"  # the message names the store file
        assert code == 2 and "cannot write: the disk is full" in out and str(store) in out, out
        assert disk.hit and not temporaries(run)
        disk.free()
    assert cli(*annotate, run)[0] == 0
    assert not differences(snapshot(run), snapshot(reference))


def test_disk_full_while_downloading_stops_and_resumes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A full disk is not a bad archive: the download stops at once (no retries, no per-sequence failures),
    keeps what it fetched, and the next call resumes it."""
    from manifests.io import StorageError
    from stages.ingest import DownloadConfig, download_eth3d
    from tests.ingest.fake_eth3d import write_eth3d_sequence
    from tests.ingest.local_server import ServerState, publish_sequence, serve

    state = ServerState()
    for name in ("seq_a", "seq_b"):
        publish_sequence(state, write_eth3d_sequence(tmp_path / "src", name, num_frames=3), name)
    state.files["/dataset_list_training.txt"] = b"seq_a\nseq_b\n"
    root = tmp_path / "eth3d"
    with serve(state) as url:
        conf = DownloadConfig(base_url=url, retry_wait_s=0.0, progress=False, chunk_size=1024)
        with monkeypatch.context() as patch:
            disk = FullDisk(patch, root / ".downloads", after=1)
            with pytest.raises(StorageError, match="cannot write: the disk is full") as info:
                download_eth3d(root, None, conf)
            assert info.value.path.name == "seq_a_mono.zip.part" and info.value.path.stat().st_size > 0
            disk.free()
        requests = len(state.requests)
        results = download_eth3d(root, None, conf)
    assert [(r.name, r.ok) for r in results] == [("seq_a", True), ("seq_b", True)]
    assert any(r[1] for r in state.requests[requests:]), "the part file was resumed with a range request"


# --- read-only run directories and unreadable datasets -----------------------------------------------


def test_a_read_only_run_directory_is_refused_and_nothing_changes(ingested: tuple[Path, Path],
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    data, run = ingested
    before = _everything(run)
    ReadOnlyTree(monkeypatch, run)
    code, out = _ingest(data, run, "--force")
    assert code == 2 and str(run) in out and "read-only" in out, out
    assert _everything(run) == before


@pytest.mark.parametrize("error, words", [(errno.EROFS, "the file system is read-only"),
                                          (errno.EACCES, "permission denied")])
def test_run_directory_outputs_that_cannot_be_written(ingested: tuple[Path, Path], tmp_path: Path, error: int,
                                                      words: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """manifests/ and state/ read-only (a remount after a disk error, results protected with chmod):
    exit 2 naming the path, nothing changed; writable again, the rerun completes."""
    data, run = ingested
    _change_calibration(data)
    reference = tmp_path / "ref"
    assert _ingest(data, reference)[0] == 0
    before = _everything(run)
    with monkeypatch.context() as patch:
        trees = [ReadOnlyTree(patch, run / "manifests", error), ReadOnlyTree(patch, run / "state", error)]
        code, out = _ingest(data, run)
        assert code == 2, out
        assert f"{run / 'manifests' / 'frames'}" in out and f"cannot write: {words}" in out, out
        assert trees[0].refused
    assert _everything(run) == before and not temporaries(run)
    assert _ingest(data, run)[0] == 0
    assert not differences(snapshot(run), snapshot(reference))


def test_an_export_folder_that_cannot_be_written(ingested: tuple[Path, Path], tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    _, run = ingested
    out_dir = tmp_path / "shared_exports"
    out_dir.mkdir()
    (out_dir / "keep.txt").write_text("someone else's file\n")
    with monkeypatch.context() as patch:
        ReadOnlyTree(patch, out_dir, errno.EACCES)
        code, out = _export(run, "scannet", "--out", out_dir)
    assert code == 2 and f"{out_dir}/seq_a" in out and "cannot create the folder: permission denied" in out, out
    assert sorted(p.name for p in out_dir.iterdir()) == ["keep.txt"]
    assert not (run / "state" / "export").exists()


def test_an_unreadable_dataset_folder(ingested: tuple[Path, Path], monkeypatch: pytest.MonkeyPatch) -> None:
    data, run = ingested
    before = _everything(run)
    with monkeypatch.context() as patch:
        UnreadableFolder(patch, data)
        code, out = _ingest(data, run)
    assert code == 2 and f"{data}: cannot read the dataset folder: Permission denied" in out, out
    assert _everything(run) == before


def test_an_unreadable_sequence_folder_fails_that_sequence(dataset: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from stages.common import InputError
    from stages.ingest import IngestConfig, SequenceRef, ingest_sequence

    folder = dataset / "seq_b"
    UnreadableFolder(monkeypatch, folder)
    with pytest.raises(InputError) as info:
        ingest_sequence(SequenceRef("seq_b", folder, "train"), "folder", IngestConfig())
    assert str(info.value) == f"{folder}: cannot read the sequence folder: Permission denied"


@pytest.mark.skipif(os.geteuid() == 0, reason="runs as root, which chmod cannot stop (see the simulated case)")
def test_an_unreadable_dataset_folder_for_real(ingested: tuple[Path, Path]) -> None:
    data, run = ingested
    before = _everything(run)
    data.chmod(0)
    try:
        code, out = _ingest(data, run)
    finally:
        data.chmod(0o755)
    assert code == 2 and f"{data}: cannot read the dataset folder" in out, out
    assert _everything(run) == before


# --- a folder where a file belongs, a file where a folder belongs --------------------------------------


def test_a_manifest_replaced_by_a_folder(ingested: tuple[Path, Path]) -> None:
    data, run = ingested
    frames = run / "manifests/frames/seq_b.parquet"
    frames.unlink()
    frames.mkdir()
    code, out = _export(run, "tum")
    assert code == 1 and f"{frames}: is a folder, not a manifest file" in out, out
    assert (run / "exports/gt/tum/seq_a.txt").exists() and not (run / "exports/gt/tum/seq_b.txt").exists()
    code, out = _ingest(data, run, "--force")
    assert code == 1 and f"{frames}: is a folder: cannot replace it with a file (move the folder away)" in out, out
    assert "ingest: 2 written, 0 skipped, 1 failed" in out and frames.is_dir()
    frames.rmdir()
    assert _ingest(data, run)[0] == 0 and read_manifest(frames, "frames").num_rows == 6

    sequences = run / "manifests/sequences.parquet"
    sequences.unlink()
    sequences.mkdir()
    code, out = _ingest(data, run)  # gathering the sequences cannot write over the folder: the command fails
    assert code == 2 and f"{sequences}: is a folder: cannot replace it with a file" in out, out


def test_export_targets_that_are_files(ingested: tuple[Path, Path]) -> None:
    _, run = ingested
    pose = run / "exports/gt/scannet/seq_a/pose"
    pose.parent.mkdir(parents=True)
    pose.write_text("not a folder\n")
    code, out = _export(run, "scannet")
    assert code == 1 and f"{pose}: is a file, not a folder: cannot replace it with the exported folder" in out, out
    assert pose.read_text() == "not a folder\n" and (run / "exports/gt/scannet/seq_b/pose/0.txt").exists()

    seq_dir = run / "exports/gt/colmap/seq_a"
    seq_dir.parent.mkdir(parents=True)
    seq_dir.write_text("not a folder\n")
    code, out = _export(run, "colmap")
    assert code == 1 and f"{seq_dir}: is a file, not a folder: cannot write {seq_dir}/sparse/0 inside it" in out, out

    tum = run / "exports/gt/tum"
    tum.write_text("not a folder\n")
    code, out = _export(run, "tum")
    assert code == 1 and "export: 0 written, 0 skipped, 3 failed" in out, out
    assert f"{tum}: is a file, not a folder: cannot write {tum}/seq_a.txt inside it" in out
    assert not temporaries(run)
