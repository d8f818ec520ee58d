"""The ETH3D downloader against a local HTTP server on 127.0.0.1 (no test touches the internet)."""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import pytest

from stages.ingest import (
    DownloadConfig,
    DownloadError,
    IngestConfig,
    discover_sequences,
    download_eth3d,
    ingest_sequence,
)
from stages.ingest.download import MARKER_NAME
from tests.ingest.fake_eth3d import write_eth3d_sequence
from tests.ingest.local_server import ServerState, closed_port, publish_sequence, serve


def _conf(base_url: str, **kw: object) -> DownloadConfig:
    kw.setdefault("retry_wait_s", 0.0)
    kw.setdefault("timeout_s", 10.0)
    kw.setdefault("progress", False)
    return DownloadConfig(base_url=base_url, **kw)  # type: ignore[arg-type]


@pytest.fixture
def state(tmp_path: Path) -> ServerState:
    """A server state publishing training sequences seq_a, seq_b and test sequence seq_t."""
    src = tmp_path / "src"
    state = ServerState()
    for name, gt in (("seq_a", True), ("seq_b", True), ("seq_t", False)):
        publish_sequence(state, write_eth3d_sequence(src, name, num_frames=3, groundtruth=gt), name)
    state.files["/dataset_list_training.txt"] = b"seq_a\nseq_b\n"
    state.files["/dataset_list_test.txt"] = b"seq_t\n"
    return state


def _archive_requests(state: ServerState) -> list[tuple[str, str | None]]:
    return [r for r in state.requests if r[0].startswith("/datasets/")]


def test_downloads_lists_and_sequences_then_ingests(tmp_path: Path, state: ServerState) -> None:
    root = tmp_path / "eth3d"
    with serve(state) as url:
        results = download_eth3d(root, None, _conf(url, progress=True))
    assert [(r.name, r.ok, r.error, r.skipped) for r in results] == [("seq_a", True, None, False), ("seq_b", True, None, False)]
    assert results[0].path == root / "seq_a"
    assert (root / "dataset_list_training.txt").read_text() == "seq_a\nseq_b\n"
    assert not (root / "seq_t").exists()
    marker = json.loads((root / "seq_a" / MARKER_NAME).read_text())
    assert marker["archives"]["mono"]["url"] == f"{url}/datasets/seq_a_mono.zip"
    assert not list((root / ".downloads").glob("*.zip*"))  # archives removed after extraction
    assert not [p for p in root.iterdir() if p.name.startswith(".extract")]
    # the downloaded folders are ETH3D sequences that ingest reads, with splits from the saved list
    refs = discover_sequences("eth3d", root, None)
    assert [(r.name, r.split) for r in refs] == [("seq_a", "train"), ("seq_b", "train")]
    out = ingest_sequence(refs[0], "eth3d", IngestConfig())
    assert out.sequence["num_frames"] == 3 and out.frames.column("gt_world_from_cam").null_count == 0


def test_rerun_skips_finished_sequences(tmp_path: Path, state: ServerState) -> None:
    root = tmp_path / "eth3d"
    with serve(state) as url:
        download_eth3d(root, ["seq_a"], _conf(url))
        state.requests.clear()
        results = download_eth3d(root, ["seq_a", "seq_b"], _conf(url))
    assert [(r.name, r.ok, r.skipped) for r in results] == [("seq_a", True, True), ("seq_b", True, False)]
    assert {p for p, _ in _archive_requests(state)} == {"/datasets/seq_b_mono.zip", "/datasets/seq_b_rgbd.zip"}


def test_offline_rerun_of_finished_sequences_needs_no_network(tmp_path: Path, state: ServerState) -> None:
    root = tmp_path / "eth3d"
    with serve(state) as url:
        download_eth3d(root, None, _conf(url))
    results = download_eth3d(root, None, _conf(f"http://127.0.0.1:{closed_port()}"))
    assert [(r.name, r.ok, r.skipped) for r in results] == [("seq_a", True, True), ("seq_b", True, True)]


def test_cut_short_transfer_is_resumed_with_a_range_request(tmp_path: Path, state: ServerState) -> None:
    path = "/datasets/seq_a_mono.zip"
    full = state.files[path]
    state.cut_once[path] = len(full) // 3
    root = tmp_path / "eth3d"
    with serve(state) as url:
        results = download_eth3d(root, ["seq_a"], _conf(url, keep_archives=True))
    assert results[0].ok, results[0].error
    mono = [r for r in state.requests if r[0] == path]
    assert mono == [(path, None), (path, f"bytes={len(full) // 3}-")]
    assert (root / ".downloads" / "seq_a_mono.zip").read_bytes() == full
    assert (root / "seq_a" / "rgb.txt").is_file() and (root / "seq_a" / "associated.txt").is_file()


def test_leftover_part_file_is_resumed(tmp_path: Path, state: ServerState) -> None:
    path = "/datasets/seq_b_rgbd.zip"
    full = state.files[path]
    root = tmp_path / "eth3d"
    (root / ".downloads").mkdir(parents=True)
    (root / ".downloads" / "seq_b_rgbd.zip.part").write_bytes(full[:100])  # a run killed mid-download
    with serve(state) as url:
        results = download_eth3d(root, ["seq_b"], _conf(url))
    assert results[0].ok, results[0].error
    assert [r for r in state.requests if r[0] == path] == [(path, "bytes=100-")]
    assert (root / "seq_b" / "depth.txt").is_file()


def test_server_ignoring_range_restarts_from_scratch(tmp_path: Path, state: ServerState) -> None:
    state.ignore_range = True
    root = tmp_path / "eth3d"
    (root / ".downloads").mkdir(parents=True)
    (root / ".downloads" / "seq_a_mono.zip.part").write_bytes(b"stale bytes from another file")
    with serve(state) as url:
        results = download_eth3d(root, ["seq_a"], _conf(url))
    assert results[0].ok, results[0].error
    assert (root / "seq_a" / "calibration.txt").is_file()


def test_truncated_archive_is_detected(tmp_path: Path, state: ServerState) -> None:
    path = "/datasets/seq_a_rgbd.zip"
    state.files[path] = state.files[path][: len(state.files[path]) // 2]  # the server's copy is truncated
    root = tmp_path / "eth3d"
    with serve(state) as url:
        results = download_eth3d(root, None, _conf(url, retries=1))
    a, b = results
    assert not a.ok and a.path is None
    assert f"{url}{path}" in a.error and "not a complete zip archive" in a.error
    assert b.ok  # the other sequence goes on
    assert len([r for r in state.requests if r[0] == path]) == 2  # retried once from scratch
    assert not (root / "seq_a" / MARKER_NAME).exists()
    assert not (root / ".downloads" / "seq_a_rgbd.zip.part").exists()


def test_missing_archive_fails_that_sequence_only(tmp_path: Path, state: ServerState) -> None:
    del state.files["/datasets/seq_b_mono.zip"]
    root = tmp_path / "eth3d"
    with serve(state) as url:
        results = download_eth3d(root, None, _conf(url))
    assert [r.ok for r in results] == [True, False]
    assert "HTTP 404" in results[1].error and "seq_b_mono.zip" in results[1].error
    assert len([r for r in state.requests if r[0] == "/datasets/seq_b_mono.zip"]) == 1  # 404 is not retried


def _zip(members: dict[str, bytes]) -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        for name, data in members.items():
            archive.writestr(name, data)
    return buffer.getvalue()


def test_zip_slip_archive_is_refused(tmp_path: Path, state: ServerState) -> None:
    state.files["/datasets/seq_a_rgbd.zip"] = _zip({"seq_a/depth.txt": b"x", "seq_a/../../evil.txt": b"pwned"})
    root = tmp_path / "data" / "eth3d"
    with serve(state) as url:
        results = download_eth3d(root, None, _conf(url))
    assert not results[0].ok and "escapes the target folder" in results[0].error
    assert "evil.txt" in results[0].error
    assert results[1].ok
    assert not list(tmp_path.rglob("evil.txt"))
    assert not (root / "seq_a").exists()


def test_flat_archives_are_handled(tmp_path: Path) -> None:
    state = ServerState()
    publish_sequence(state, write_eth3d_sequence(tmp_path / "src", "flat_seq", num_frames=2), "flat_seq", flat=True)
    state.files["/dataset_list_training.txt"] = b"flat_seq\n"
    root = tmp_path / "eth3d"
    with serve(state) as url:
        results = download_eth3d(root, None, _conf(url))
    assert results[0].ok, results[0].error
    refs = discover_sequences("eth3d", root, None)
    assert ingest_sequence(refs[0], "eth3d", IngestConfig()).sequence["num_frames"] == 2


def test_test_split_names_are_found(tmp_path: Path, state: ServerState) -> None:
    root = tmp_path / "eth3d"
    with serve(state) as url:
        results = download_eth3d(root, ["seq_t"], _conf(url))  # splits=("training",) by default
    assert results[0].ok, results[0].error
    assert (root / "dataset_list_test.txt").read_text() == "seq_t\n"
    refs = discover_sequences("eth3d", root, None)
    assert [(r.name, r.split) for r in refs] == [("seq_t", "test")]
    assert ingest_sequence(refs[0], "eth3d", IngestConfig()).sequence["has_ground_truth"] is False


def test_unknown_name_is_refused_before_downloading(tmp_path: Path, state: ServerState) -> None:
    with serve(state) as url:
        with pytest.raises(DownloadError, match=r"unknown ETH3D sequence\(s\) seq_zz; known: seq_a, seq_b, seq_t"):
            download_eth3d(tmp_path / "eth3d", ["seq_a", "seq_zz"], _conf(url))
    assert not _archive_requests(state)


def test_unsafe_names_in_lists_are_ignored(tmp_path: Path, state: ServerState) -> None:
    state.files["/dataset_list_training.txt"] = b"seq_a\n../../etc\n"
    with serve(state) as url:
        results = download_eth3d(tmp_path / "eth3d", None, _conf(url))
    assert [r.name for r in results] == ["seq_a"]


def test_unreachable_server_gives_a_clear_message(tmp_path: Path) -> None:
    port = closed_port()
    root = tmp_path / "eth3d"
    with pytest.raises(DownloadError) as info:
        download_eth3d(root, None, _conf(f"http://127.0.0.1:{port}/data/slam/", retries=1))
    message = str(info.value)
    assert message.startswith(f"cannot reach http://127.0.0.1:{port}/data/slam/dataset_list_training.txt: ")
    assert "refused" in message.lower()
    assert f"check the network or pass --base-url / download the data by hand into {root}" in message


def test_wrong_base_url_names_the_url(tmp_path: Path, state: ServerState) -> None:
    with serve(state) as url:
        with pytest.raises(DownloadError, match=r"/nowhere/dataset_list_training.txt: HTTP 404"):
            download_eth3d(tmp_path / "eth3d", None, _conf(url + "/nowhere"))


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="splits"):
        DownloadConfig(splits=("train",))
    assert DownloadConfig(base_url="http://x/y/").base_url == "http://x/y"
    assert DownloadConfig().base_url == "https://www.eth3d.net/data/slam"
    with pytest.raises(ValueError, match="retries"):
        DownloadConfig(retries=-1)


def test_complete_copy_made_by_hand_is_left_alone(tmp_path: Path, state: ServerState) -> None:
    root = tmp_path / "eth3d"
    by_hand = write_eth3d_sequence(root, "seq_a", num_frames=2)
    before = (by_hand / "associated.txt").read_text()
    with serve(state) as url:
        results = download_eth3d(root, None, _conf(url))
    assert [(r.name, r.ok, r.skipped) for r in results] == [("seq_a", True, True), ("seq_b", True, False)]
    assert {p for p, _ in _archive_requests(state)} == {"/datasets/seq_b_mono.zip", "/datasets/seq_b_rgbd.zip"}
    assert (by_hand / "associated.txt").read_text() == before
    # offline, with no saved lists, the folders on disk are enough
    (root / "dataset_list_training.txt").unlink()
    results = download_eth3d(root, None, _conf(f"http://127.0.0.1:{closed_port()}"))
    assert [(r.name, r.ok) for r in results] == [("seq_a", True), ("seq_b", True)]
    with pytest.raises(DownloadError, match="cannot reach"):
        download_eth3d(root, ["seq_a", "seq_c"], _conf(f"http://127.0.0.1:{closed_port()}"))


def test_incomplete_copy_is_completed(tmp_path: Path, state: ServerState) -> None:
    root = tmp_path / "eth3d"
    partial = write_eth3d_sequence(root, "seq_a", num_frames=2)
    for name in ("depth.txt", "associated.txt"):
        (partial / name).unlink()
    (partial / "notes.txt").write_text("mine\n")
    with serve(state) as url:
        results = download_eth3d(root, ["seq_a"], _conf(url))
    assert results[0].ok and not results[0].skipped
    assert (partial / MARKER_NAME).is_file() and (partial / "notes.txt").read_text() == "mine\n"
    assert len((partial / "associated.txt").read_text().splitlines()) == 3  # the server's copy
    assert ingest_sequence(discover_sequences("eth3d", root, ["seq_a"])[0], "eth3d", IngestConfig()).frames.num_rows == 3


def test_downloaded_folders_are_readable_by_others(tmp_path: Path, state: ServerState) -> None:
    root = tmp_path / "eth3d"
    with serve(state) as url:
        download_eth3d(root, ["seq_a"], _conf(url))
    assert (root / "seq_a").stat().st_mode & 0o755 == 0o755


def test_archives_without_the_listed_images_fail_and_are_fetched_again(tmp_path: Path) -> None:
    from tests.ingest.local_server import MONO_PARTS, zip_sequence

    source = write_eth3d_sequence(tmp_path / "src", "nodepth", num_frames=3)
    state = ServerState()
    state.files["/dataset_list_training.txt"] = b"nodepth\n"
    state.files["/datasets/nodepth_mono.zip"] = zip_sequence(source, MONO_PARTS, "nodepth")
    state.files["/datasets/nodepth_rgbd.zip"] = zip_sequence(source, ("depth.txt", "associated.txt"), "nodepth")
    root = tmp_path / "data"
    (root / ".extract-nodepth-stale1").mkdir(parents=True)  # left by a run killed while extracting
    with serve(state) as url:
        (result,) = download_eth3d(root, ["nodepth"], DownloadConfig(base_url=url, retry_wait_s=0.0, progress=False))
        assert not result.ok and "lack 3 of the images associated.txt lists" in result.error
        assert "archives deleted" in result.error
        assert not (root / "nodepth" / ".download_complete.json").exists()
        assert not list(root.glob(".extract-*")) and not list((root / ".downloads").glob("*.zip"))
        publish_sequence(state, source, "nodepth")  # the mirror is fixed: the next run recovers
        (result,) = download_eth3d(root, ["nodepth"], DownloadConfig(base_url=url, retry_wait_s=0.0, progress=False))
    assert result.ok and (root / "nodepth" / "depth").is_dir()
