"""Simulated storage faults for in-process tests: a disk that fills up, a read-only tree, an unreadable folder.

Tests run as root here, where permission bits stop nothing, and may not mount a small tmpfs; so the
faults are injected at the OS boundary the code really goes through (raw file writes, ``os.open``,
``os.mkdir``, ``os.replace``, ...) and raise the ``OSError`` the kernel would, with the same errno. Only
paths below the faulty folder are affected, as with a full or read-only file system mounted there.
"""

from __future__ import annotations

import builtins
import errno
import io
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

PROC_FD = Path("/proc/self/fd")


def _fd_path(fd: int) -> Path | None:
    try:
        return Path(os.readlink(PROC_FD / str(fd)))
    except OSError:
        return None


def _below(path: Any, root: Path, dir_fd: int | None = None) -> bool:
    """True when ``path`` (str, bytes, PathLike; relative to ``dir_fd`` or the cwd) lies in ``root``."""
    if isinstance(path, int):
        found = _fd_path(path)
        return found is not None and _inside(found, root)
    path = os.fsdecode(path)
    if dir_fd is not None and not os.path.isabs(path):
        base = _fd_path(dir_fd)
        if base is None:
            return False
        path = os.path.join(base, path)
    return _inside(Path(os.path.abspath(path)), root)


def _inside(path: Path, root: Path) -> bool:
    return path == root or root in path.parents


def require_proc_fd() -> None:
    if not PROC_FD.is_dir():
        pytest.skip("needs /proc/self/fd to tell which file a descriptor belongs to")


class FullDisk:
    """The file system holding ``root`` fills up.

    From the ``after``-th raw write into a file below ``root`` on (1-based), writes fail with ENOSPC; that
    write lands half its bytes first, as a real short write does. With ``at="fsync"`` the writes pass and
    the ``after``-th ``os.fsync`` fails instead (delayed allocation, NFS). ``count`` is the number of
    writes (or fsyncs) seen, so a run with a huge ``after`` measures a command; ``hit`` lists the files
    that met the full disk. Raw writes are those of files opened for writing with ``os.fdopen`` (every
    atomic write of the pipeline) or ``open`` (a stage's own arrays). ``logs/`` below ``root`` is left
    alone: logging swallows its write errors, printing each, which would only bury the command's output.
    ``free()`` makes space again.
    """

    def __init__(self, monkeypatch: pytest.MonkeyPatch, root: Path, after: int = 1, at: str = "write") -> None:
        require_proc_fd()
        assert at in ("write", "fsync")
        self.root, self.after, self.at = Path(root).resolve(), after, at
        self.spared = self.root / "logs"
        self.count, self.full = 0, True
        self.hit: list[Path] = []
        real_fdopen, real_fsync = os.fdopen, os.fsync
        disk = self

        def no_space(path: Path) -> OSError:
            disk.hit.append(path)
            return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        class _Raw(io.FileIO):
            def write(self, data: Any) -> int:  # type: ignore[override]
                if not disk.full or disk.at != "write":
                    return super().write(data)
                disk.count += 1
                if disk.count < disk.after:
                    return super().write(data)
                view = memoryview(data).cast("B")
                if disk.count == disk.after and len(view) > 1:
                    super().write(view[: len(view) // 2])  # a short write, then the disk is full
                raise no_space(Path(self.name))

        def affected(path: Path | None) -> bool:
            return path is not None and _inside(path, disk.root) and not _inside(path, disk.spared)

        def wrap(fd: int, path: Path, mode: str, encoding: str | None) -> Any:
            raw = _Raw(fd, "w", closefd=True)
            raw.name = str(path)  # type: ignore[misc]
            buffered = io.BufferedWriter(raw)
            return buffered if "b" in mode else io.TextIOWrapper(buffered, encoding=encoding or "utf-8")

        def fdopen(fd: int, mode: str = "r", *args: Any, **kwargs: Any) -> Any:
            path = _fd_path(fd)
            if "w" not in mode or not affected(path):
                return real_fdopen(fd, mode, *args, **kwargs)
            return wrap(fd, path, mode, kwargs.get("encoding"))  # type: ignore[arg-type]

        real_open = builtins.open
        flags_of = {"w": os.O_WRONLY | os.O_CREAT | os.O_TRUNC, "a": os.O_WRONLY | os.O_CREAT | os.O_APPEND,
                    "x": os.O_WRONLY | os.O_CREAT | os.O_EXCL}

        def open_(file: Any, mode: str = "r", *args: Any, **kwargs: Any) -> Any:
            kind = mode.replace("b", "").replace("t", "")
            if isinstance(file, int) or kind not in flags_of:
                return real_open(file, mode, *args, **kwargs)
            path = Path(os.path.abspath(os.fsdecode(file)))
            if not affected(path):
                return real_open(file, mode, *args, **kwargs)
            return wrap(os.open(path, flags_of[kind], 0o666), path, mode, kwargs.get("encoding"))

        def fsync(fd: int) -> None:
            path = _fd_path(fd)
            if disk.full and disk.at == "fsync" and affected(path) and path.is_file():  # type: ignore[union-attr]
                disk.count += 1
                if disk.count >= disk.after:
                    raise no_space(path)
            real_fsync(fd)

        monkeypatch.setattr(os, "fdopen", fdopen)
        monkeypatch.setattr(builtins, "open", open_)
        monkeypatch.setattr(io, "open", open_)
        monkeypatch.setattr(os, "fsync", fsync)

    def free(self) -> None:
        """Space was freed: writes succeed again."""
        self.full = False


class ReadOnlyTree:
    """Everything below ``root`` refuses changes with ``error`` (EROFS: a read-only mount, the state an
    ext4 file system is remounted in after an I/O error; EACCES: a folder the user may not write).
    Reading still works. ``lift()`` ends it."""

    WRITE_FLAGS = os.O_WRONLY | os.O_RDWR | os.O_CREAT | os.O_TRUNC | os.O_APPEND

    def __init__(self, monkeypatch: pytest.MonkeyPatch, root: Path, error: int = errno.EROFS) -> None:
        require_proc_fd()
        self.root, self.error, self.active = Path(root).resolve(), error, True
        self.refused: list[str] = []
        tree = self

        def refuse(path: Any) -> None:
            tree.refused.append(os.fsdecode(path) if not isinstance(path, int) else f"fd {path}")
            raise OSError(tree.error, os.strerror(tree.error), os.fsdecode(path) if not isinstance(path, int) else None)

        def guard(real: Callable[..., Any], *path_args: tuple[int, str]) -> Callable[..., Any]:
            """``path_args``: (position of a path argument, name of its dir_fd keyword)."""

            def wrapped(*args: Any, **kwargs: Any) -> Any:
                if tree.active:
                    for k, fd_name in path_args:
                        if k < len(args) and _below(args[k], tree.root, kwargs.get(fd_name)):
                            refuse(args[k])
                return real(*args, **kwargs)

            return wrapped

        real_open, real_builtin_open = os.open, builtins.open

        def os_open(path: Any, flags: int, *args: Any, **kwargs: Any) -> int:
            if tree.active and flags & tree.WRITE_FLAGS and _below(path, tree.root, kwargs.get("dir_fd")):
                refuse(path)
            return real_open(path, flags, *args, **kwargs)

        def open_(file: Any, mode: str = "r", *args: Any, **kwargs: Any) -> Any:
            if tree.active and any(c in mode for c in "wax+") and not isinstance(file, int) and _below(file, tree.root):
                refuse(file)
            return real_builtin_open(file, mode, *args, **kwargs)

        monkeypatch.setattr(os, "open", os_open)
        monkeypatch.setattr(builtins, "open", open_)
        monkeypatch.setattr(io, "open", open_)
        one = ((0, "dir_fd"),)
        two = ((0, "src_dir_fd"), (1, "dst_dir_fd"))
        for name, path_args in (("mkdir", one), ("rmdir", one), ("unlink", one), ("remove", one), ("chmod", one),
                                ("utime", one), ("replace", two), ("rename", two), ("link", two),
                                ("symlink", ((1, "dir_fd"),))):
            monkeypatch.setattr(os, name, guard(getattr(os, name), *path_args))

    def lift(self) -> None:
        self.active = False


class UnreadableFolder:
    """Listing ``root`` fails with EACCES, as for a folder without read permission (its files, reached
    by name, still open: the 'x' bit is kept)."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch, root: Path) -> None:
        self.root = Path(root).resolve()
        folder = self

        def guard(real: Callable[..., Any]) -> Callable[..., Any]:
            def wrapped(path: Any = ".", *args: Any, **kwargs: Any) -> Any:
                if not isinstance(path, int) and Path(os.path.abspath(os.fsdecode(path))) == folder.root:
                    raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), os.fsdecode(path))
                return real(path, *args, **kwargs)

            return wrapped

        monkeypatch.setattr(os, "listdir", guard(os.listdir))
        monkeypatch.setattr(os, "scandir", guard(os.scandir))
