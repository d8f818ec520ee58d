"""Parsers for the text files of a TUM / ETH3D sequence: image lists, associations, calibration.

Every problem raises :class:`InputError` naming the file and, where it applies, the line. Image paths in
the lists are relative to the list's folder (the sequence folder) and must stay inside it.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

from stages.common import InputError


@dataclass(frozen=True)
class ListEntry:
    """One ``<timestamp> <relative path>`` line of rgb.txt / depth.txt."""

    timestamp: float
    path: str
    line: int


@dataclass(frozen=True)
class AssociatedEntry:
    """One ``<rgb_ts> <rgb path> <depth_ts> <depth path>`` line of associated.txt."""

    rgb_timestamp: float
    rgb_path: str
    depth_timestamp: float
    depth_path: str
    line: int


def listed_path(folder: Path, list_path: Path, line: int, entry: str, real_folder: Path | None = None) -> Path:
    """The file a list line names: ``folder / entry`` normalised, confined to the sequence folder.

    A list comes from an untrusted download as much as an image does, so an entry may not point the
    pipeline anywhere else on the machine: an absolute path, a ``..`` that climbs out of ``folder`` and a
    path that leads out through a symlink (the file itself or a folder on the way) are refused. Symlinks
    that stay inside ``folder`` are fine. The returned path keeps the entry's own spelling (normalised,
    symlinks not followed), as the frames manifest records it.

    Args:
        folder: the sequence folder (absolute); where it is itself a symlink, its target is the folder.
        real_folder: ``os.path.realpath(folder)`` when the caller has it (saves a lookup per entry).

    Raises:
        InputError: naming ``list_path`` and the line.
    """
    if os.path.isabs(entry):
        raise InputError(list_path, f"line {line}: {entry!r} is an absolute path; list entries must be "
                         "relative to the sequence folder")
    path = Path(os.path.normpath(folder / entry))
    if not _inside(path, folder):
        raise InputError(list_path, f"line {line}: {entry!r} leads outside the sequence folder {folder}")
    real = Path(os.path.realpath(path))
    if not _inside(real, real_folder or Path(os.path.realpath(folder))):
        raise InputError(list_path, f"line {line}: {entry!r} leads outside the sequence folder {folder} "
                         f"through a symlink (to {real})")
    return path


def _inside(path: Path, folder: Path) -> bool:
    """True when ``path`` is ``folder`` or below it (both absolute and normalised)."""
    return path == folder or folder in path.parents


def _read_lines(path: Path) -> list[tuple[int, list[str]]]:
    """Non-empty, non-comment lines of a text file as (line number, fields)."""
    if not path.is_file():
        raise InputError(path, "file does not exist" if not path.exists() else "not a regular file")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, f"cannot read file: {exc}") from exc
    out = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if stripped and not stripped.startswith("#"):
            out.append((lineno, stripped.split()))
    return out


def _timestamp(path: Path, lineno: int, value: str) -> float:
    try:
        ts = float(value)
    except ValueError:
        raise InputError(path, f"line {lineno}: timestamp {value!r} is not a number") from None
    if not math.isfinite(ts):
        raise InputError(path, f"line {lineno}: timestamp {value!r} is not finite")
    return ts


def _check_increasing(path: Path, stamps: list[tuple[float, int]]) -> None:
    """Raise InputError at the first line whose timestamp is not after the previous one."""
    for (prev, prev_line), (ts, line) in zip(stamps, stamps[1:]):
        if ts <= prev:
            what = "duplicate timestamp" if ts == prev else "timestamps not sorted"
            raise InputError(path, f"line {line}: {what}: {ts:.6f} after {prev:.6f} (line {prev_line})")


def read_image_list(path: Path) -> list[ListEntry]:
    """Parse rgb.txt / depth.txt: ``#`` header lines, then ``<timestamp> <relative path>``.

    Raises:
        InputError: missing file, malformed line, a path that leaves the list's folder (see
            :func:`listed_path`), no entries, or timestamps not strictly increasing.
    """
    entries = []
    folder = Path(os.path.abspath(path.parent))
    real = Path(os.path.realpath(folder))
    for lineno, fields in _read_lines(path):
        if len(fields) != 2:
            raise InputError(path, f"line {lineno}: expected '<timestamp> <path>', got {len(fields)} fields")
        listed_path(folder, path, lineno, fields[1], real)
        entries.append(ListEntry(_timestamp(path, lineno, fields[0]), fields[1], lineno))
    if not entries:
        raise InputError(path, "list is empty: no image entries")
    _check_increasing(path, [(e.timestamp, e.line) for e in entries])
    return entries


def read_associations(path: Path) -> list[AssociatedEntry]:
    """Parse associated.txt: ``<rgb_ts> <rgb path> <depth_ts> <depth path>`` per line.

    Raises:
        InputError: missing file, malformed line, a path that leaves the list's folder (see
            :func:`listed_path`), no entries, or rgb (or depth) timestamps not strictly increasing.
    """
    entries = []
    folder = Path(os.path.abspath(path.parent))
    real = Path(os.path.realpath(folder))
    for lineno, fields in _read_lines(path):
        if len(fields) != 4:
            raise InputError(
                path, f"line {lineno}: expected '<rgb_ts> <rgb path> <depth_ts> <depth path>', got {len(fields)} fields"
            )
        listed_path(folder, path, lineno, fields[1], real)
        listed_path(folder, path, lineno, fields[3], real)
        entries.append(
            AssociatedEntry(
                _timestamp(path, lineno, fields[0]), fields[1], _timestamp(path, lineno, fields[2]), fields[3], lineno
            )
        )
    if not entries:
        raise InputError(path, "list is empty: no associated frames")
    _check_increasing(path, [(e.rgb_timestamp, e.line) for e in entries])
    _check_increasing(path, [(e.depth_timestamp, e.line) for e in entries])
    return entries


def read_calibration(path: Path) -> tuple[float, float, float, float]:
    """Parse calibration.txt: one line ``fx fy cx cy`` (ETH3D pixel convention, stored as is).

    Raises:
        InputError: missing file, not exactly four finite numbers, or non-positive focal lengths.
    """
    lines = _read_lines(path)
    if not lines:
        raise InputError(path, "calibration file is empty: expected one line 'fx fy cx cy'")
    if len(lines) > 1:
        raise InputError(path, f"line {lines[1][0]}: expected one line 'fx fy cx cy', found {len(lines)} lines")
    lineno, fields = lines[0]
    if len(fields) != 4:
        raise InputError(path, f"line {lineno}: expected 4 values 'fx fy cx cy', got {len(fields)}")
    try:
        fx, fy, cx, cy = (float(v) for v in fields)
    except ValueError:
        raise InputError(path, f"line {lineno}: not a number in {' '.join(fields)!r}") from None
    if not all(math.isfinite(v) for v in (fx, fy, cx, cy)):
        raise InputError(path, f"line {lineno}: NaN or infinite value")
    if fx <= 0 or fy <= 0:
        raise InputError(path, f"line {lineno}: focal lengths must be positive, got fx={fx} fy={fy}")
    return fx, fy, cx, cy
