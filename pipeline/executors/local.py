"""The sequential executor: every unit in this process, one after another (the runner's historic behaviour).

``cpu_budget``: the cores each unit may use (:mod:`stages.common.cpus`), torch's and OpenCV's threads included;
1 for ``--jobs 1`` (one core: the opt-out of using the others), every core when the automatic choice runs a
single sequence here."""

from __future__ import annotations

from collections import deque
from typing import TYPE_CHECKING

from . import Executor

if TYPE_CHECKING:
    from ..runner import Stage, StageReport, Unit
    from ..state import StateStore


def _set_library_threads(torch_threads: int, cv2_threads: int | None = None) -> tuple[int, int]:
    """Set torch's and OpenCV's thread counts (OpenCV's to ``torch_threads`` unless given); the previous pair."""
    import cv2
    import torch

    saved = (torch.get_num_threads(), cv2.getNumThreads())
    if torch.get_num_threads() != torch_threads:
        torch.set_num_threads(torch_threads)
    cv2.setNumThreads(torch_threads if cv2_threads is None else cv2_threads)
    return saved


class LocalExecutor(Executor):
    name = "local"

    def __init__(self, cpu_budget: int = 1) -> None:
        self.cpu_budget = cpu_budget
        self._queue: deque[tuple[Stage, Unit, StateStore, StageReport]] = deque()

    def submit(self, stage: Stage, unit: Unit, store: StateStore, report: StageReport) -> None:
        self._queue.append((stage, unit, store, report))

    def wait_one(self) -> tuple[Stage, Unit]:
        from stages.common.cpus import set_cpu_budget

        from ..runner import run_unit_here

        stage, unit, store, report = self._queue.popleft()
        set_cpu_budget(self.cpu_budget)
        saved = _set_library_threads(self.cpu_budget)
        try:
            run_unit_here(unit, store, report)
        finally:
            _set_library_threads(*saved)
            set_cpu_budget(None)
        return stage, unit

    def in_flight(self) -> int:
        return len(self._queue)

    def abandon(self) -> None:
        self._queue.clear()
