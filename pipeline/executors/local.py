"""The sequential executor: every unit in this process, one after another (the runner's historic behaviour)."""

from __future__ import annotations

from collections import deque
from typing import TYPE_CHECKING

from . import Executor

if TYPE_CHECKING:
    from ..runner import Stage, StageReport, Unit
    from ..state import StateStore


class LocalExecutor(Executor):
    name = "local"

    def __init__(self) -> None:
        self._queue: deque[tuple[Stage, Unit, StateStore, StageReport]] = deque()

    def submit(self, stage: Stage, unit: Unit, store: StateStore, report: StageReport) -> None:
        self._queue.append((stage, unit, store, report))

    def wait_one(self) -> tuple[Stage, Unit]:
        from ..runner import run_unit_here

        stage, unit, store, report = self._queue.popleft()
        run_unit_here(unit, store, report)
        return stage, unit

    def in_flight(self) -> int:
        return len(self._queue)

    def abandon(self) -> None:
        self._queue.clear()
