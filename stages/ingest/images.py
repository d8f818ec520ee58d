"""Image checks without full decoding: PNG headers (IHDR), OpenCV decoding for everything else.

A colour image must be 8-bit with 1, 3 or 4 channels (greyscale is accepted: the features stage loads
images with OpenCV as 3-channel colour). A depth image must be 16-bit with a single channel.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stages.common import InputError

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PNG_END = b"\x00\x00\x00\x00IEND\xaeB`\x82"  # the empty IEND chunk (length, type, CRC) every PNG ends with
# PNG colour type -> (name, channels); palette images decode to 3 channels.
PNG_COLOUR_TYPES = {0: ("greyscale", 1), 2: ("RGB", 3), 3: ("palette", 3), 4: ("greyscale+alpha", 2), 6: ("RGBA", 4)}


@dataclass(frozen=True)
class ImageInfo:
    """What an image file holds: size in pixels, bits per sample and channels."""

    width: int
    height: int
    bit_depth: int
    channels: int
    kind: str  # e.g. "RGB", "greyscale"


def read_png_header(path: Path) -> ImageInfo | None:
    """The IHDR of a PNG file, or None when the file is not a PNG (no PNG signature). Also checks the
    file's last 12 bytes are the IEND chunk, which catches cut-short files (downloads, copies) cheaply.

    Raises:
        InputError: the file cannot be read, is empty, or is a PNG with a broken header.
    """
    try:
        with open(path, "rb") as handle:
            head = handle.read(33)
            if head.startswith(PNG_SIGNATURE):
                handle.seek(max(0, handle.seek(0, 2) - len(PNG_END)))
                tail = handle.read()
    except OSError as exc:
        raise InputError(path, f"cannot read image: {exc.strerror or exc}") from exc
    if not head:
        raise InputError(path, "image file is empty")
    if not head.startswith(PNG_SIGNATURE):
        return None
    if len(head) < 33 or head[12:16] != b"IHDR":
        raise InputError(path, "broken PNG: no IHDR header (truncated file?)")
    if tail != PNG_END:
        raise InputError(path, "truncated PNG: the file does not end with the IEND chunk")
    width, height, bit_depth, colour_type = struct.unpack(">IIBB", head[16:26])
    if colour_type not in PNG_COLOUR_TYPES or width == 0 or height == 0:
        raise InputError(path, f"broken PNG header: size {width}x{height}, colour type {colour_type}")
    kind, channels = PNG_COLOUR_TYPES[colour_type]
    return ImageInfo(int(width), int(height), int(bit_depth), channels, kind)


def decode_image_info(path: Path) -> ImageInfo:
    """Decode an image with OpenCV (unchanged depth and channels) and describe it.

    Raises:
        InputError: OpenCV cannot decode the file.
    """
    import cv2

    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as exc:
        raise InputError(path, f"cannot read image: {exc.strerror or exc}") from exc
    if data.size == 0:
        raise InputError(path, "image file is empty")
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if image is None:
        raise InputError(path, "cannot decode image (corrupt or not an image)")
    bits = {np.dtype(np.uint8): 8, np.dtype(np.uint16): 16}.get(image.dtype, image.dtype.itemsize * 8)
    channels = 1 if image.ndim == 2 else image.shape[2]
    kind = {1: "greyscale", 2: "greyscale+alpha", 3: "RGB", 4: "RGBA"}.get(channels, f"{channels}-channel")
    if image.dtype.kind == "f":
        kind = f"float {kind}"
    return ImageInfo(int(image.shape[1]), int(image.shape[0]), bits, channels, kind)


def image_info(path: Path, mode: str) -> ImageInfo | None:
    """Describe the image at ``path`` as ``mode`` asks ("header", "decode" or "none").

    "header" reads the PNG header and decodes non-PNG files; "decode" always decodes (and checks a
    PNG's header against its pixels); "none" only checks the file exists and returns None.

    Raises:
        InputError: the file is missing, unreadable or not a decodable image.
    """
    if not path.is_file():
        problem = "image is a folder, not a file" if path.is_dir() else "image file does not exist"
        raise InputError(path, problem)
    if mode == "none":
        return None
    header = read_png_header(path)
    if mode == "header" and header is not None:
        return header
    decoded = decode_image_info(path)
    if header is not None and (header.width, header.height) != (decoded.width, decoded.height):
        raise InputError(path, f"PNG header says {header.width}x{header.height} but pixels are {decoded.width}x{decoded.height}")
    return decoded


def check_colour(path: Path, info: ImageInfo) -> None:
    """Colour images must be 8-bit. Raises InputError naming the file otherwise."""
    if info.bit_depth != 8 or "float" in info.kind:
        raise InputError(path, f"colour image must be 8-bit, found {info.bit_depth}-bit {info.kind}")


def check_depth(path: Path, info: ImageInfo) -> None:
    """Depth images must be 16-bit single-channel. Raises InputError naming the file otherwise."""
    if info.bit_depth != 16 or "float" in info.kind:
        raise InputError(path, f"depth must be 16-bit, found {info.bit_depth}-bit {info.kind}")
    if info.channels != 1:
        raise InputError(path, f"depth must be a single channel, found {info.kind} ({info.channels} channels)")
