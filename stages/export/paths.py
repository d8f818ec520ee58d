"""Output paths: safe sequence folder names and atomic replacement of whole folders."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path


def sequence_dir(out_dir: Path, sequence: str) -> Path:
    """``out_dir / sequence``, refusing names that would escape ``out_dir``."""
    if not sequence or sequence in (".", "..") or "/" in sequence or "\\" in sequence:
        raise ValueError(f"sequence name {sequence!r} cannot be used as a folder name")
    return Path(out_dir) / sequence


@contextlib.contextmanager
def atomic_dir(target: Path) -> Iterator[Path]:
    """Yield an empty temporary folder beside ``target``; on clean exit it replaces ``target``.

    A previous ``target`` is moved aside first and deleted only after the new folder is in place, so a
    crash leaves either the old folder, the new one, or the old one under a ``.old`` name.
    On an exception the temporary folder is removed and ``target`` is untouched.
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes 0700 folders; exports are meant to be shared
    try:
        yield tmp
        old = None
        if target.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".old", dir=target.parent))
            os.rmdir(old)
            os.replace(target, old)
        os.replace(tmp, target)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def files_under(folder: Path) -> list[Path]:
    """Every regular file below ``folder``, sorted."""
    return sorted(p for p in Path(folder).rglob("*") if p.is_file())
