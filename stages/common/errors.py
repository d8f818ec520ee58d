"""Errors for bad input data: always name the file and say what is wrong with it."""

from __future__ import annotations

import os
from pathlib import Path


class InputError(Exception):
    """A dataset file that is missing, unreadable or malformed.

    The message is ``"<path>: <problem>"`` so a user can go straight to the file.
    """

    def __init__(self, path: str | os.PathLike[str], problem: str) -> None:
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")
