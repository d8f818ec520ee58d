"""List entries must stay inside their sequence folder: no absolute paths, no escaping '..', no symlinks out."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from manifests import read_manifest
from stages.common import InputError
from stages.ingest import IngestConfig, SequenceRef, ingest_sequence
from stages.ingest.lists import listed_path
from tests.ingest.fake_eth3d import frame_timestamps, write_eth3d_sequence, write_rgb, write_tum_sequence

FIRST_RGB = f"rgb/{frame_timestamps(4)[0]:.6f}.png"


def _ingest(folder: Path, dataset: str = "eth3d"):  # noqa: ANN202 - IngestedSequence
    return ingest_sequence(SequenceRef(folder.name, folder, "train"), dataset, IngestConfig())


def _replace_entry(folder: Path, list_name: str, old: str, new: str) -> None:
    """Point every line of ``list_name`` that names ``old`` at ``new`` instead."""
    path = folder / list_name
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new))


def _refused(folder: Path, list_name: str, line: int, entry: str, problem: str, dataset: str = "eth3d") -> InputError:
    with pytest.raises(InputError) as info:
        _ingest(folder, dataset)
    err = info.value
    assert err.path == folder / list_name, str(err)
    assert str(err).startswith(f"{folder / list_name}: line {line}: {entry!r} "), str(err)
    assert problem in err.problem, str(err)
    return err


@pytest.fixture
def seq(tmp_path: Path) -> Path:
    return write_eth3d_sequence(tmp_path / "data", "seq_a", num_frames=4)


@pytest.fixture
def outside(tmp_path: Path) -> Path:
    """A valid image outside the sequence folder: the escape would have worked before."""
    path = tmp_path / "data" / "outside.png"
    write_rgb(path)
    return path


def test_relative_escape_is_refused(seq: Path, outside: Path) -> None:
    # the case: '../outside.png' as the first image of associated.txt and rgb.txt
    _replace_entry(seq, "associated.txt", FIRST_RGB, "../outside.png")
    _replace_entry(seq, "rgb.txt", FIRST_RGB, "../outside.png")
    _refused(seq, "associated.txt", 1, "../outside.png", "leads outside the sequence folder")


def test_escape_that_returns_elsewhere_is_refused(seq: Path, tmp_path: Path) -> None:
    # 'rgb/../../seq_b/rgb/x.png' climbs out and into a sibling sequence: still outside this one
    sibling = write_eth3d_sequence(tmp_path / "data", "seq_b", num_frames=4)
    entry = f"rgb/../../seq_b/{FIRST_RGB}"
    assert (seq / entry).exists() and (sibling / FIRST_RGB).exists()
    _replace_entry(seq, "associated.txt", FIRST_RGB, entry)
    _replace_entry(seq, "rgb.txt", FIRST_RGB, entry)
    _refused(seq, "associated.txt", 1, entry, "leads outside the sequence folder")


def test_escape_in_a_list_that_associated_does_not_use_is_refused(seq: Path, outside: Path) -> None:
    lines = (seq / "depth.txt").read_text().splitlines()
    (seq / "depth.txt").write_text("\n".join([*lines, "2000.000000 ../../outside.png"]) + "\n")
    _refused(seq, "depth.txt", len(lines) + 1, "../../outside.png", "leads outside the sequence folder")


def test_absolute_path_is_refused(seq: Path, outside: Path) -> None:
    _replace_entry(seq, "associated.txt", FIRST_RGB, str(outside))
    _replace_entry(seq, "rgb.txt", FIRST_RGB, str(outside))
    _refused(seq, "associated.txt", 1, str(outside), "is an absolute path")


def test_absolute_path_into_the_sequence_itself_is_refused(seq: Path) -> None:
    # even one that names a file of this very sequence: lists are relative, so a moved copy still works
    _replace_entry(seq, "associated.txt", FIRST_RGB, str(seq / FIRST_RGB))
    _replace_entry(seq, "rgb.txt", FIRST_RGB, str(seq / FIRST_RGB))
    _refused(seq, "associated.txt", 1, str(seq / FIRST_RGB), "is an absolute path")


def test_symlinked_image_leading_out_is_refused(seq: Path, outside: Path) -> None:
    (seq / FIRST_RGB).unlink()
    (seq / FIRST_RGB).symlink_to(outside)
    err = _refused(seq, "associated.txt", 1, FIRST_RGB, "through a symlink")
    assert str(outside) in err.problem


def test_symlinked_folder_leading_out_is_refused(seq: Path, tmp_path: Path) -> None:
    elsewhere = tmp_path / "elsewhere" / "depth"
    shutil.copytree(seq / "depth", elsewhere)
    shutil.rmtree(seq / "depth")
    (seq / "depth").symlink_to(elsewhere, target_is_directory=True)
    first_depth = f"depth/{frame_timestamps(4)[0] + 0.001:.6f}.png"
    _refused(seq, "associated.txt", 1, first_depth, "through a symlink")


def test_dangling_symlink_leading_out_is_refused(seq: Path, tmp_path: Path) -> None:
    (seq / FIRST_RGB).unlink()
    (seq / FIRST_RGB).symlink_to(tmp_path / "not_there.png")
    _refused(seq, "associated.txt", 1, FIRST_RGB, "through a symlink")


def test_escape_in_a_tum_list_is_refused(tmp_path: Path, outside: Path) -> None:
    folder = write_tum_sequence(tmp_path / "data")
    first = (folder / "rgb.txt").read_text().splitlines()[2].split()[1]
    _replace_entry(folder, "rgb.txt", first, "../outside.png")
    _refused(folder, "rgb.txt", 3, "../outside.png", "leads outside the sequence folder", dataset="tum")


def test_nested_subfolders_and_inner_symlinks_still_work(seq: Path) -> None:
    """Entries that stay inside: a nested subfolder, './', a '..' that stays in, a symlink within."""
    stamps = frame_timestamps(4)
    moves = {
        f"rgb/{stamps[0]:.6f}.png": "rgb/sub/0001.png",
        f"rgb/{stamps[1]:.6f}.png": "./rgb/sub/deeper/0002.png",
        f"rgb/{stamps[2]:.6f}.png": "rgb/sub/../0003.png",
    }
    for old, new in moves.items():
        (seq / new).parent.mkdir(parents=True, exist_ok=True)
        os.replace(seq / old, seq / new)
        _replace_entry(seq, "associated.txt", old, new)
        _replace_entry(seq, "rgb.txt", old, new)
    last = f"rgb/{stamps[3]:.6f}.png"
    os.replace(seq / last, seq / "rgb" / "real_0004.png")
    (seq / last).symlink_to("real_0004.png")  # relative symlink inside the sequence
    out = _ingest(seq)
    assert out.sequence["status"] == "ok" and out.frames.num_rows == 4
    assert out.frames.column("rgb_path").to_pylist() == [
        (seq / "rgb/sub/0001.png").as_posix(),
        (seq / "rgb/sub/deeper/0002.png").as_posix(),
        (seq / "rgb/0003.png").as_posix(),
        (seq / last).as_posix(),  # the listed name, not the symlink's target
    ]


def test_a_sequence_folder_reached_through_a_symlink_still_works(seq: Path, tmp_path: Path) -> None:
    link = tmp_path / "linked_data"
    link.symlink_to(seq.parent, target_is_directory=True)
    assert _ingest(link / "seq_a").frames.num_rows == 4


def test_listed_path_refuses_each_kind_of_escape(tmp_path: Path) -> None:
    folder = tmp_path / "seq"
    (folder / "rgb").mkdir(parents=True)
    (folder / "out").symlink_to(tmp_path, target_is_directory=True)
    lst = folder / "rgb.txt"
    assert listed_path(folder, lst, 1, "rgb/a.png") == folder / "rgb" / "a.png"
    assert listed_path(folder, lst, 1, "rgb//./a.png") == folder / "rgb" / "a.png"
    cases = [("/etc/passwd", "absolute path"), ("..", "leads outside"), ("rgb/../../x.png", "leads outside"),
             ("out/x.png", "through a symlink")]
    for entry, problem in cases:
        with pytest.raises(InputError, match=problem) as info:
            listed_path(folder, lst, 7, entry)
        assert str(info.value).startswith(f"{lst}: line 7: {entry!r}")


def test_escaping_sequence_fails_alone_in_a_pipeline_run(tmp_path: Path) -> None:
    from tests.pipeline.helpers import cli

    data = tmp_path / "data"
    for name in ("seq_a", "seq_b", "seq_c"):
        write_eth3d_sequence(data, name, num_frames=4)
    write_rgb(data / "outside.png")
    _replace_entry(data / "seq_b", "associated.txt", FIRST_RGB, "../outside.png")
    _replace_entry(data / "seq_b", "rgb.txt", FIRST_RGB, "../outside.png")
    run = tmp_path / "run"
    code, out = cli("ingest", "--dataset", "folder", "--root", data, "--run-dir", run)
    assert code == 1, out
    assert "ingest: 2 written, 0 skipped, 1 failed" in out
    rows = {r["name"]: r for r in read_manifest(run / "manifests/sequences.parquet", "sequences").to_pylist()}
    assert [rows[n]["status"] for n in ("seq_a", "seq_b", "seq_c")] == ["ok", "failed", "ok"]
    listing = data / "seq_b" / "associated.txt"
    assert rows["seq_b"]["error"].startswith(f"{listing}: line 1: '../outside.png' leads outside")
    assert not (run / "manifests/frames/seq_b.parquet").exists()


def test_downloaded_archive_whose_list_escapes_is_refused(tmp_path: Path) -> None:
    from stages.ingest import DownloadConfig, download_eth3d
    from tests.ingest.local_server import MONO_PARTS, RGBD_PARTS, ServerState, serve, zip_sequence

    source = write_eth3d_sequence(tmp_path / "src", "evil", num_frames=3)
    root = tmp_path / "data"
    write_rgb(root / "outside.png")  # exists, so the "every listed image was extracted" check alone would pass
    _replace_entry(source, "associated.txt", FIRST_RGB, "../outside.png")
    _replace_entry(source, "rgb.txt", FIRST_RGB, "../outside.png")
    state = ServerState()
    state.files["/dataset_list_training.txt"] = b"evil\n"
    state.files["/datasets/evil_mono.zip"] = zip_sequence(source, MONO_PARTS, "evil")
    state.files["/datasets/evil_rgbd.zip"] = zip_sequence(source, RGBD_PARTS, "evil")
    with serve(state) as url:
        (result,) = download_eth3d(root, ["evil"], DownloadConfig(base_url=url, retry_wait_s=0.0, progress=False))
    assert not result.ok
    assert "associated.txt in the archive is refused: line 1: '../outside.png' leads outside" in result.error
    assert not (root / "evil").exists()
