"""One writing command per run directory at a time (an advisory lock the OS drops if the process dies)."""

from __future__ import annotations

import fcntl
import os
from pathlib import Path
from typing import IO


class RunDirBusy(Exception):
    """Another syncpose command holds the run directory."""


class RunDirLock:
    """``flock`` on ``<run-dir>/.lock``; held for the life of the command, released by the OS on a kill."""

    def __init__(self, run_dir: Path) -> None:
        self.path = Path(run_dir) / ".lock"
        self._handle: IO[str] | None = None

    def acquire(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        handle = open(self.path, "a+", encoding="utf-8")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            holder = handle.read().strip() or "unknown"
            handle.close()
            raise RunDirBusy(
                f"{self.path.parent}: another syncpose command (pid {holder}) is writing to this run directory; "
                "wait for it to finish or use another --run-dir"
            ) from None
        handle.seek(0)
        handle.truncate()
        handle.write(f"{os.getpid()}\n")
        handle.flush()
        self._handle = handle

    def release(self) -> None:
        if self._handle is not None:
            fcntl.flock(self._handle, fcntl.LOCK_UN)
            self._handle.close()
            self._handle = None
