"""Results a command prints (status and evaluation tables) go to stdout, unwrapped when piped."""

from __future__ import annotations

import sys

from rich.console import Console, RenderableType

PIPED_WIDTH = 200  # rich assumes 80 columns off a terminal, which folds paths and numbers


def print_result(renderable: RenderableType) -> None:
    """Print a table or text to stdout (created per call, so redirections made later are honoured)."""
    console = Console(file=sys.stdout, width=None if sys.stdout.isatty() else PIPED_WIDTH)
    console.print(renderable)
