"""PNG header reading agrees with OpenCV decoding; non-PNG images are decoded."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from stages.common import InputError
from stages.ingest.images import check_colour, check_depth, decode_image_info, image_info, read_png_header


@pytest.mark.parametrize(
    ("array", "bits", "channels"),
    [
        (np.zeros((7, 11, 3), np.uint8), 8, 3),
        (np.zeros((7, 11), np.uint8), 8, 1),
        (np.zeros((7, 11, 4), np.uint8), 8, 4),
        (np.zeros((7, 11), np.uint16), 16, 1),
        (np.zeros((7, 11, 3), np.uint16), 16, 3),
    ],
)
def test_png_header_matches_decoding(tmp_path: Path, array: np.ndarray, bits: int, channels: int) -> None:
    path = tmp_path / "img.png"
    assert cv2.imwrite(str(path), array)
    header, decoded = read_png_header(path), decode_image_info(path)
    assert header is not None
    assert (header.width, header.height, header.bit_depth, header.channels) == (11, 7, bits, channels)
    assert (decoded.width, decoded.height, decoded.bit_depth, decoded.channels) == (11, 7, bits, channels)


def test_greyscale_colour_is_accepted(tmp_path: Path) -> None:
    path = tmp_path / "grey.png"
    assert cv2.imwrite(str(path), np.zeros((5, 6), np.uint8))
    info = image_info(path, "header")
    assert info is not None
    check_colour(path, info)  # no error
    with pytest.raises(InputError, match="depth must be 16-bit, found 8-bit"):
        check_depth(path, info)


def test_non_png_is_decoded(tmp_path: Path) -> None:
    path = tmp_path / "frame.jpg"
    assert cv2.imwrite(str(path), np.full((9, 13, 3), 128, np.uint8))
    assert read_png_header(path) is None
    info = image_info(path, "header")
    assert info is not None and (info.width, info.height, info.bit_depth, info.channels) == (13, 9, 8, 3)


def test_16bit_tiff_depth_is_accepted(tmp_path: Path) -> None:
    path = tmp_path / "depth.tiff"
    assert cv2.imwrite(str(path), np.full((9, 13), 5000, np.uint16))
    info = image_info(path, "header")
    assert info is not None
    check_depth(path, info)


def test_none_mode_only_checks_existence(tmp_path: Path) -> None:
    path = tmp_path / "x.png"
    path.write_bytes(b"garbage")
    assert image_info(path, "none") is None
    with pytest.raises(InputError, match="image file does not exist"):
        image_info(tmp_path / "missing.png", "none")
