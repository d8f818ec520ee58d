"""The default local executor (no ``--jobs``): the cores a machine has, used by as many sequences as there are.

Before each stage (or chain of per-sequence stages) the runner says how many units can run side by side
(:meth:`Executor.expect`: its sequences). Several: a process pool of min(cores, sequences) workers, each
unit on cores / workers cores, so one sequence's sync or refine runs on one core while the next one's
features are extracted on the other. One: the unit runs in this process with every core, and the features
stage extracts its frames in parallel chunks. Results are the same either way (and the same as ``--jobs 1``):
only where a unit runs changes, never what it computes.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

from . import Executor
from .local import LocalExecutor
from .pool import PRELOAD, ProcessPool

if TYPE_CHECKING:
    from ..runner import Stage, StageReport, Unit
    from ..state import StateStore

log = logging.getLogger("syncpose.pipeline")


class AutoExecutor(Executor):
    name = "local"

    def __init__(self, cores: int, retries: int = 3, preload: tuple[str, ...] = PRELOAD) -> None:
        self.cores = max(1, cores)
        self.retries = retries
        self.preload = preload  # what the pool's forkserver imports
        self._local = LocalExecutor(cpu_budget=self.cores)
        self._pool: ProcessPool | None = None
        self._width = 1
        self._current: Executor = self._local

    def describe(self) -> str:
        return (f"local, {self.cores} cores: a process pool of min({self.cores}, sequences) workers for several "
                "sequences, this process with every core for one (--jobs 1: one unit at a time on one core)")

    @property
    def capacity(self) -> int:
        return self._width

    def expect(self, parallel: int) -> None:
        if self._current.in_flight():
            return  # never switch with units in flight
        width = max(1, min(self.cores, parallel))
        if width > 1:
            if self._pool is None:
                # Sized once, for the cores: a later stage with fewer sequences submits fewer units at once.
                self._pool = ProcessPool(self.cores, retries=self.retries, cpu_budget=max(1, self.cores // width),
                                         preload=self.preload)
                log.info("%d sequences: a process pool of %d workers", parallel, self.cores)
            self._current = self._pool
        else:
            self._current = self._local
        self._width = width

    def submit(self, stage: Stage, unit: Unit, store: StateStore, report: StageReport) -> None:
        self._current.submit(stage, unit, store, report)

    def wait_one(self) -> tuple[Stage, Unit]:
        return self._current.wait_one()

    def in_flight(self) -> int:
        return self._current.in_flight()

    def abandon(self) -> None:
        self._current.abandon()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()
            self._pool = None
        self._local.close()
        self._current = self._local
