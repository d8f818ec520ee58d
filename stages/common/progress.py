"""Progress bars for loops a user waits for.

All bars share one rich console on stderr (``CONSOLE``), which the pipeline's log handler also uses, so
log lines print above the bars instead of tearing them. Inside :func:`progress_session` every
:func:`track` call adds a task to the one live display (rich allows only one at a time); outside it,
``track`` opens a transient display of its own. Off a terminal rich draws nothing live.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterable, Iterator
from typing import TypeVar

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

T = TypeVar("T")

CONSOLE = Console(stderr=True)
_active: Progress | None = None


def _new_progress(transient: bool) -> Progress:
    return Progress(
        TextColumn("[progress.description]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=CONSOLE,
        transient=transient,
        disable=not CONSOLE.is_terminal,  # pipes and CI logs get the log lines only
    )


@contextlib.contextmanager
def progress_session() -> Iterator[Progress]:
    """One live display for a whole run; nested :func:`track` loops become its tasks."""
    global _active
    if _active is not None:  # already inside a session: reuse it
        yield _active
        return
    with _new_progress(transient=True) as progress:
        _active = progress
        try:
            yield progress
        finally:
            _active = None


def track(items: Iterable[T], description: str, total: int | None = None) -> Iterator[T]:
    """Iterate ``items`` while showing a progress bar (total from ``len(items)`` when not given)."""
    if total is None and hasattr(items, "__len__"):
        total = len(items)  # type: ignore[arg-type]
    with progress_session() as progress:
        task = progress.add_task(description, total=total)
        try:
            for item in items:
                yield item
                progress.advance(task)
        finally:
            progress.remove_task(task)
