"""Progress bars for loops a user waits for (rich; plain log-friendly output when not a terminal)."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from typing import TypeVar

from rich.progress import track as _rich_track

T = TypeVar("T")


def track(items: Iterable[T], description: str, total: int | None = None) -> Iterator[T]:
    """Iterate ``items`` with a transient rich progress bar on stderr."""
    from rich.console import Console

    yield from _rich_track(items, description=description, total=total, console=Console(stderr=True), transient=True)
