"""The package logger: rich output on stderr (shared with the progress bars) and a log file per command."""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path

from rich.logging import RichHandler

from stages.common.progress import CONSOLE

LOGGER_NAME = "syncpose"


def setup_logging(verbose: bool = False, log_dir: Path | None = None) -> logging.Logger:
    """Configure the ``syncpose`` logger once per command; returns it. Re-configuring replaces handlers."""
    logger = logging.getLogger(LOGGER_NAME)
    for handler in list(logger.handlers):
        logger.removeHandler(handler)
        handler.close()
    logger.setLevel(logging.DEBUG)
    logger.propagate = False
    if CONSOLE.is_terminal:
        console: logging.Handler = RichHandler(console=CONSOLE, show_path=False, markup=False)
    else:  # pipes and CI logs: one unwrapped line per message, so paths stay greppable
        console = logging.StreamHandler(sys.stderr)
        console.setFormatter(logging.Formatter("%(asctime)s %(levelname)-7s %(message)s", "%H:%M:%S"))
    console.setLevel(logging.DEBUG if verbose else logging.INFO)
    logger.addHandler(console)
    if log_dir is not None:
        log_dir.mkdir(parents=True, exist_ok=True)
        stamp = time.strftime("%Y%m%d-%H%M%S")
        file_handler = logging.FileHandler(log_dir / f"syncpose-{stamp}.log", encoding="utf-8")
        file_handler.setLevel(logging.DEBUG)
        file_handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        logger.addHandler(file_handler)
    return logger
