"""Zip archives: completeness checks and extraction that refuses paths escaping the target folder."""

from __future__ import annotations

import shutil
import stat
import zipfile
from pathlib import Path, PurePosixPath

from stages.common import InputError


class ArchiveError(InputError):
    """An archive that is incomplete, corrupt or unsafe to extract; the message names the file."""


def verify_zip(path: Path) -> int:
    """Check that ``path`` is a complete zip: readable central directory and every member's CRC.

    Returns:
        The number of members.

    Raises:
        ArchiveError: truncated, corrupt or not a zip.
    """
    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
            count = len(archive.infolist())
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError, ValueError) as exc:
        raise ArchiveError(path, f"not a complete zip archive (truncated or corrupt download?): {exc}") from exc
    if bad is not None:
        raise ArchiveError(path, f"not a complete zip archive: member {bad!r} fails its CRC check")
    return count


def _member_parts(archive_path: Path, info: zipfile.ZipInfo) -> tuple[str, ...]:
    """The safe relative path parts of a member; raises ArchiveError for anything that could escape."""
    name = info.filename
    mode = info.external_attr >> 16
    if stat.S_ISLNK(mode):
        raise ArchiveError(archive_path, f"refusing to extract {name!r}: symbolic links are not allowed")
    posix = name.replace("\\", "/")
    if posix.startswith("/") or (len(posix) > 1 and posix[1] == ":"):
        raise ArchiveError(archive_path, f"refusing to extract {name!r}: absolute path escapes the target folder")
    parts = tuple(p for p in PurePosixPath(posix).parts if p not in ("", "."))
    if ".." in parts:
        raise ArchiveError(archive_path, f"refusing to extract {name!r}: '..' escapes the target folder")
    return parts


def safe_extract(archive_path: Path, target: Path, strip_top: str | None = None) -> list[Path]:
    """Extract every member of a zip into ``target``, refusing members that would land outside it.

    Every member is checked before anything is written: absolute paths, ``..`` components and symlinks
    raise :class:`ArchiveError`. If ``strip_top`` is given and every member lies under a top folder of
    that name, that folder level is removed (``<seq>/rgb/x.png`` -> ``rgb/x.png``); a flat archive is
    extracted as is.

    Returns:
        The files written.
    """
    target = Path(target)
    target.mkdir(parents=True, exist_ok=True)
    root = target.resolve()
    written = []
    with zipfile.ZipFile(archive_path) as archive:
        members = [(info, _member_parts(archive_path, info)) for info in archive.infolist()]
        members = [(info, parts) for info, parts in members if parts]
        if strip_top and members and all(parts[0] == strip_top for _, parts in members):
            members = [(info, parts[1:]) for info, parts in members if len(parts) > 1]
        for info, parts in members:
            dest = root.joinpath(*parts)
            if dest.resolve() != dest or not dest.is_relative_to(root):
                raise ArchiveError(archive_path, f"refusing to extract {info.filename!r}: it escapes the target folder")
        for info, parts in members:
            dest = root.joinpath(*parts)
            if info.is_dir():
                dest.mkdir(parents=True, exist_ok=True)
                continue
            dest.parent.mkdir(parents=True, exist_ok=True)
            with archive.open(info) as src, open(dest, "wb") as out:
                shutil.copyfileobj(src, out, 1 << 20)
            written.append(dest)
    return written
