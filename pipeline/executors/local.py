"""The sequential executor: every unit in this process, one after another (the runner's historic behaviour).

``cpu_budget``: the cores each unit may use (:mod:`stages.common.cpus`), torch's and OpenCV's threads included;
1 for ``--jobs 1`` (one core: the opt-out of using the others), every core when the automatic choice runs a
single sequence here."""

from __future__ import annotations

import os
import sys
from collections import deque
from typing import TYPE_CHECKING

from . import Executor

if TYPE_CHECKING:
    from ..runner import Stage, StageReport, Unit
    from ..state import StateStore


def _set_library_threads(threads: int) -> tuple[int | None, int, str | None]:
    """Set torch's and OpenCV's thread counts to ``threads``; what to restore.

    Torch is not imported for this: ingest, export and evaluate units never use it, and importing it costs
    seconds. Where it is not loaded yet, OMP_NUM_THREADS is set instead, which torch reads for its intra-op
    threads when a unit imports it (restored after the unit; torch, once loaded, keeps the count)."""
    import cv2

    torch = sys.modules.get("torch")
    saved_env = os.environ.get("OMP_NUM_THREADS")
    if torch is None:
        saved_torch = None
        os.environ["OMP_NUM_THREADS"] = str(threads)
    else:
        saved_torch = torch.get_num_threads()
        if saved_torch != threads:
            torch.set_num_threads(threads)
    saved = (saved_torch, cv2.getNumThreads(), saved_env)
    cv2.setNumThreads(threads)
    return saved


def _restore_library_threads(saved: tuple[int | None, int, str | None]) -> None:
    """Undo :func:`_set_library_threads` (torch only where it was loaded before)."""
    import cv2

    torch_threads, cv2_threads, env = saved
    torch = sys.modules.get("torch")
    if torch is not None and torch_threads is not None and torch.get_num_threads() != torch_threads:
        torch.set_num_threads(torch_threads)
    cv2.setNumThreads(cv2_threads)
    if env is None:
        os.environ.pop("OMP_NUM_THREADS", None)
    else:
        os.environ["OMP_NUM_THREADS"] = env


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
            _restore_library_threads(saved)
            set_cpu_budget(None)
        return stage, unit

    def in_flight(self) -> int:
        return len(self._queue)

    def abandon(self) -> None:
        self._queue.clear()
