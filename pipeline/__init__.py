"""syncpose orchestration: typer CLI, dataset presets, the stage graph, fingerprints and resume."""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("syncpose")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+source"
