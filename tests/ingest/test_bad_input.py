"""Every kind of bad input gives an InputError naming the file and the problem; others go on."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from manifests import read_manifest, write_manifest
from stages.common import InputError
from stages.ingest import IngestConfig, SequenceRef, discover_sequences, failed_sequence_row, ingest_sequence
from tests.ingest.fake_eth3d import frame_timestamps, write_depth, write_eth3d_sequence, write_rgb


def _ingest(folder: Path, dataset: str = "eth3d", **conf: object) -> None:
    ingest_sequence(SequenceRef(folder.name, folder, "train"), dataset, IngestConfig(**conf))  # type: ignore[arg-type]


def _expect(folder: Path, file: Path, problem: str, dataset: str = "eth3d", **conf: object) -> InputError:
    with pytest.raises(InputError) as info:
        _ingest(folder, dataset, **conf)
    assert info.value.path == file, str(info.value)
    assert problem in info.value.problem, str(info.value)
    assert str(info.value).startswith(f"{file}: ")
    return info.value


def _rgb(folder: Path, k: int) -> Path:
    return folder / f"rgb/{frame_timestamps(4)[k]:.6f}.png"


def _depth(folder: Path, k: int) -> Path:
    return folder / f"depth/{frame_timestamps(4)[k] + 0.001:.6f}.png"


@pytest.fixture
def seq(tmp_path: Path) -> Path:
    return write_eth3d_sequence(tmp_path, "seq_a", num_frames=4)



def _swap_lines(path: Path, first: int, second: int) -> None:
    """Swap two lines (0-based) of a text file."""
    lines = path.read_text().splitlines()
    lines[first], lines[second] = lines[second], lines[first]
    path.write_text("\n".join(lines) + "\n")

def test_missing_image(seq: Path) -> None:
    _rgb(seq, 2).unlink()
    err = _expect(seq, _rgb(seq, 2), "image file does not exist")
    assert "associated.txt line 3" in err.problem


@pytest.mark.parametrize("mode", ["header", "decode", "none"])
def test_missing_depth_in_every_mode(seq: Path, mode: str) -> None:
    _depth(seq, 3).unlink()
    _expect(seq, _depth(seq, 3), "image file does not exist", verify_images=mode)


def test_unreadable_image_garbage(seq: Path) -> None:
    _rgb(seq, 1).write_bytes(b"this is not an image at all")
    _expect(seq, _rgb(seq, 1), "cannot decode image")


def test_unreadable_image_empty(seq: Path) -> None:
    _depth(seq, 0).write_bytes(b"")
    _expect(seq, _depth(seq, 0), "image file is empty")


def test_unreadable_image_is_a_folder(seq: Path) -> None:
    _rgb(seq, 0).unlink()
    _rgb(seq, 0).mkdir()
    _expect(seq, _rgb(seq, 0), "image is a folder")


def test_truncated_png_caught_by_header_check_and_decoding(seq: Path) -> None:
    data = _rgb(seq, 1).read_bytes()
    _rgb(seq, 1).write_bytes(data[: len(data) // 2])
    _expect(seq, _rgb(seq, 1), "truncated PNG: the file does not end with the IEND chunk", verify_images="header")
    _expect(seq, _rgb(seq, 1), "truncated PNG", verify_images="decode")


def test_corrupt_png_body_caught_only_when_decoding(seq: Path) -> None:
    data = bytearray(_rgb(seq, 1).read_bytes())
    data[40:-12] = bytes(len(data) - 52)  # header and IEND intact, compressed pixels zeroed
    _rgb(seq, 1).write_bytes(bytes(data))
    _ingest(seq, verify_images="header")  # header mode reads only the ends of the file
    _expect(seq, _rgb(seq, 1), "cannot decode image", verify_images="decode")


def test_broken_png_header(seq: Path) -> None:
    _rgb(seq, 1).write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 4)
    _expect(seq, _rgb(seq, 1), "broken PNG")


@pytest.mark.parametrize("mode", ["header", "decode"])
def test_8bit_depth(seq: Path, mode: str) -> None:
    write_depth(_depth(seq, 2), dtype=np.uint8)
    _expect(seq, _depth(seq, 2), "depth must be 16-bit, found 8-bit", verify_images=mode)


def test_16bit_colour_depth(seq: Path) -> None:
    assert cv2.imwrite(str(_depth(seq, 1)), np.full((24, 32, 3), 1000, np.uint16))
    _expect(seq, _depth(seq, 1), "depth must be a single channel, found RGB")


def test_16bit_colour_image(seq: Path) -> None:
    assert cv2.imwrite(str(_rgb(seq, 1)), np.full((24, 32, 3), 1000, np.uint16))
    _expect(seq, _rgb(seq, 1), "colour image must be 8-bit, found 16-bit")


@pytest.mark.parametrize("mode", ["header", "decode", "none"])
def test_wrong_size_depth(seq: Path, mode: str) -> None:
    write_depth(_depth(seq, 0), width=16, height=12)  # frame 0: checked in every mode
    _expect(seq, _depth(seq, 0), "depth is 16x12 but its colour image", verify_images=mode)


def test_rgb_depth_size_mismatch_later_frame(seq: Path) -> None:
    write_rgb(_rgb(seq, 2), width=40, height=30)
    _expect(seq, _depth(seq, 2), "depth is 32x24 but its colour image")


def test_frame_size_changes_within_sequence(seq: Path) -> None:
    write_rgb(_rgb(seq, 3), width=40, height=30)
    write_depth(_depth(seq, 3), width=40, height=30)
    _expect(seq, _rgb(seq, 3), "image is 40x30 but the sequence's first frame is 32x24")


def test_empty_associated_list(seq: Path) -> None:
    (seq / "associated.txt").write_text("")
    _expect(seq, seq / "associated.txt", "list is empty")


def test_empty_rgb_list(seq: Path) -> None:
    (seq / "rgb.txt").write_text("# color images\n# timestamp filename\n")
    _expect(seq, seq / "rgb.txt", "list is empty")


def test_unsorted_associated_list(seq: Path) -> None:
    _swap_lines(seq / "associated.txt", 1, 2)
    _expect(seq, seq / "associated.txt", "line 3: timestamps not sorted")


def test_unsorted_depth_list(seq: Path) -> None:
    _swap_lines(seq / "depth.txt", 3, 4)  # two header lines first
    _expect(seq, seq / "depth.txt", "line 5: timestamps not sorted")


def test_duplicate_timestamp(seq: Path) -> None:
    lines = (seq / "associated.txt").read_text().splitlines()
    (seq / "associated.txt").write_text("\n".join([lines[0], lines[0], *lines[1:]]) + "\n")
    _expect(seq, seq / "associated.txt", "line 2: duplicate timestamp")


def test_malformed_list_line(seq: Path) -> None:
    (seq / "associated.txt").write_text("1000.0 rgb/1000.000000.png\n")
    _expect(seq, seq / "associated.txt", "line 1: expected '<rgb_ts> <rgb path> <depth_ts> <depth path>'")


def test_association_not_in_rgb_list(seq: Path) -> None:
    lines = (seq / "rgb.txt").read_text().splitlines()
    (seq / "rgb.txt").write_text("\n".join(lines[:3] + lines[4:]) + "\n")  # drop frame 1 from rgb.txt
    _expect(seq, seq / "associated.txt", "line 2: rgb/")


def test_missing_associated_list(seq: Path) -> None:
    (seq / "associated.txt").unlink()
    _expect(seq, seq / "associated.txt", "file does not exist")


def test_missing_calibration(seq: Path) -> None:
    (seq / "calibration.txt").unlink()
    _expect(seq, seq / "calibration.txt", "file does not exist: calibration 'fx fy cx cy' is needed")


def test_malformed_calibration(seq: Path) -> None:
    (seq / "calibration.txt").write_text("20 21 15.5\n")
    _expect(seq, seq / "calibration.txt", "expected 4 values 'fx fy cx cy', got 3")


def test_nan_quaternion_in_ground_truth(seq: Path) -> None:
    lines = (seq / "groundtruth.txt").read_text().splitlines()
    fields = lines[3].split()
    fields[5] = "nan"
    lines[3] = " ".join(fields)
    (seq / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    _expect(seq, seq / "groundtruth.txt", "line 4: NaN or infinite value")


def test_non_unit_quaternion_in_ground_truth(seq: Path) -> None:
    lines = (seq / "groundtruth.txt").read_text().splitlines()
    fields = lines[2].split()
    fields[4:8] = ["0.5", "0.5", "0.5", "0.9"]
    lines[2] = " ".join(fields)
    (seq / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    _expect(seq, seq / "groundtruth.txt", "line 3: quaternion norm")


def test_folder_that_is_not_a_sequence(tmp_path: Path) -> None:
    folder = tmp_path / "holiday_photos"
    folder.mkdir()
    (folder / "notes.md").write_text("hi\n")
    _expect(folder, folder, "not a sequence folder: no rgb.txt/associated.txt")


def test_missing_sequence_folder(tmp_path: Path) -> None:
    _expect(tmp_path / "gone", tmp_path / "gone", "sequence folder does not exist")


def test_bad_sequence_beside_good_ones(tmp_path: Path) -> None:
    write_eth3d_sequence(tmp_path, "a_good")
    bad = write_eth3d_sequence(tmp_path, "b_bad")
    write_eth3d_sequence(tmp_path, "c_good", groundtruth=False)
    (tmp_path / "d_not_a_sequence").mkdir()
    write_depth(bad / f"depth/{frame_timestamps(4)[1] + 0.001:.6f}.png", dtype=np.uint8)

    rows, frame_counts = [], {}
    for ref in discover_sequences("eth3d", tmp_path, None):
        try:
            out = ingest_sequence(ref, "eth3d", IngestConfig())
        except InputError as exc:
            rows.append(failed_sequence_row(ref, "eth3d", str(exc)))
            continue
        rows.append(out.sequence)
        frame_counts[ref.name] = out.frames.num_rows
    write_manifest("sequences", rows, tmp_path / "sequences.parquet")
    table = read_manifest(tmp_path / "sequences.parquet", "sequences").to_pylist()
    by_name = {row["name"]: row for row in table}
    assert frame_counts == {"a_good": 4, "c_good": 4}
    assert [by_name[n]["status"] for n in ("a_good", "b_bad", "c_good", "d_not_a_sequence")] == ["ok", "failed", "ok", "failed"]
    assert "depth must be 16-bit, found 8-bit" in by_name["b_bad"]["error"]
    assert by_name["b_bad"]["error"].startswith(str(bad / "depth"))
    assert by_name["b_bad"]["num_frames"] == 0 and by_name["b_bad"]["has_ground_truth"] is True
    assert "not a sequence folder" in by_name["d_not_a_sequence"]["error"]
    assert by_name["a_good"]["error"] is None


def test_unsorted_ground_truth(seq: Path) -> None:
    _swap_lines(seq / "groundtruth.txt", 3, 4)  # two header lines first
    _expect(seq, seq / "groundtruth.txt", "line 5: timestamps not strictly increasing")
