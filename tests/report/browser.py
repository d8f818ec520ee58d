"""Headless Chromium for the report tests (Debian's ``chromium``; `make install` / .ci/run install it)."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

NAMES = ("chromium", "chromium-browser", "google-chrome")
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars", "--no-first-run",
         "--disable-extensions", "--allow-file-access-from-files")


def chromium() -> str:
    """The browser's path; skips the test where none is installed."""
    for name in NAMES:
        path = shutil.which(name)
        if path:
            return path
    pytest.skip("no headless Chromium (apt-get install -y chromium; `make install` does it)")


def dump_dom(page: Path, timeout: float = 120) -> str:
    """The DOM after the page's scripts ran, as Chromium serialises it."""
    result = subprocess.run([chromium(), *FLAGS, "--dump-dom", page.resolve().as_uri()], capture_output=True,
                            text=True, timeout=timeout)
    assert result.returncode == 0, result.stderr[-2000:]
    return result.stdout


def screenshot(page: Path, out: Path, width: int = 1280, height: int = 1800, timeout: float = 120) -> Path:
    result = subprocess.run([chromium(), *FLAGS, f"--window-size={width},{height}", f"--screenshot={out}",
                             page.resolve().as_uri()], capture_output=True, text=True, timeout=timeout)
    assert result.returncode == 0 and out.is_file(), result.stderr[-2000:]
    return out
