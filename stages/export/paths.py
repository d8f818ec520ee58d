"""Output paths: safe sequence folder names, atomic replacement of whole folders, free-space checks."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from manifests import ManifestError
from manifests.io import StorageError, make_folder, storage_error


def sequence_dir(out_dir: Path, sequence: str) -> Path:
    """``out_dir / sequence``, refusing names that would escape ``out_dir``."""
    if not sequence or sequence in (".", "..") or "/" in sequence or "\\" in sequence:
        raise ValueError(f"sequence name {sequence!r} cannot be used as a folder name")
    return Path(out_dir) / sequence


@contextlib.contextmanager
def atomic_dir(target: Path) -> Iterator[Path]:
    """Yield an empty temporary folder beside ``target``; on clean exit it replaces ``target``.

    The files written into it are fsynced first. A previous ``target`` is moved aside and deleted only
    after the new folder is in place (and moved back if that fails), so a crash leaves either the old
    folder, the new one, or the old one under a ``.old`` name. On an exception the temporary folder is
    removed and ``target`` is untouched.

    Raises:
        StorageError: the folder cannot be written where it is stored (disk full, read-only, ...).
        ManifestError: ``target`` (or a folder above it) is a file.
    """
    target = Path(target)
    make_folder(target.parent, target)
    if target.exists() and not target.is_dir():
        raise ManifestError(target, "is a file, not a folder: cannot replace it with the exported folder "
                            "(move the file away)")
    tmp: Path | None = None
    old: Path | None = None
    try:
        tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent))
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes 0700 folders; exports are meant to be shared
        yield tmp
        _fsync_tree(tmp)
        if target.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".old", dir=target.parent))
            os.rmdir(old)
            os.replace(target, old)
        os.replace(tmp, target)
        tmp = None
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException as exc:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
            if old is not None and not target.exists():
                with contextlib.suppress(OSError):
                    os.replace(old, target)  # the new folder did not land: put the old one back
        error = storage_error(target, exc)
        if isinstance(exc, StorageError) and tmp is not None and tmp in exc.path.parents:
            # a file written into the temporary folder: name it where it was going to be
            error = StorageError(target / exc.path.relative_to(tmp), exc.problem, exc.errno)
        if error is None or error is exc:
            raise
        raise error from exc


def _fsync_tree(folder: Path) -> None:
    """fsync every file below ``folder``, then the folders: the rename that follows publishes whole files."""
    folders = [folder]
    for path in sorted(folder.rglob("*")):
        if path.is_dir() and not path.is_symlink():
            folders.append(path)
        elif path.is_file():
            fd = os.open(path, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
    for path in reversed(folders):
        with contextlib.suppress(OSError):  # not every filesystem lets a folder be opened for fsync
            fd = os.open(path, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)


def disk_is_full(folder: Path) -> bool:
    """True when the file system holding ``folder`` has no free block or no free inode left."""
    try:
        st = os.statvfs(folder)
    except OSError:
        return False
    return st.f_bavail == 0 or (st.f_files > 0 and st.f_favail == 0)


def files_under(folder: Path) -> list[Path]:
    """Every regular file below ``folder``, sorted."""
    return sorted(p for p in Path(folder).rglob("*") if p.is_file())
