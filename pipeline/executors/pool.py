"""A local process pool (``--jobs N``): units of a stage run N at a time in worker processes.

Workers come from a ``forkserver`` (``concurrent.futures.ProcessPoolExecutor``): a clean single-threaded
process forks them, so they inherit none of the driver's threads, locks, progress display or torch/OpenMP
thread pools (forking the driver itself after planning would inherit all of those). Each worker gets the
unit's id with the stage as picklable data (:class:`~pipeline.executors.spec.StageSpec`), builds and plans
the stage once per process, and runs the unit; the driver records it. The same path serves Ray, so one
mechanism is tested by both.

A worker that dies (SIGKILL, OOM) breaks the whole pool in ``concurrent.futures``: every unit in flight
then is resubmitted to a fresh pool, up to ``retries`` more times, and recorded as failed after that.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import TYPE_CHECKING

from stages.common.progress import track

from .. import faults
from . import Executor
from .remote import record_lost, record_outcome
from .spec import StageSpec
from .worker import FAILED, UnitOutcome, execute_unit, init_pool_worker

if TYPE_CHECKING:
    from ..runner import Stage, StageReport, Unit
    from ..state import StateStore


class ProcessPool(Executor):
    name = "local"

    def __init__(self, jobs: int, retries: int = 3) -> None:
        self.jobs = jobs
        self.retries = retries
        self._pool: ProcessPoolExecutor | None = None

    def describe(self) -> str:
        return f"local process pool, {self.jobs} jobs"

    def _get_pool(self) -> ProcessPoolExecutor:
        if self._pool is None:
            context = multiprocessing.get_context("forkserver")
            context.set_forkserver_preload(["pipeline.executors.worker", "pipeline.steps", "pipeline.steps.estimate_steps"])
            self._pool = ProcessPoolExecutor(self.jobs, mp_context=context, initializer=init_pool_worker,
                                             initargs=(os.getpid(),))
        return self._pool

    def _discard_pool(self) -> None:
        """Stop the pool now: pending units are dropped, running ones killed (their writes are atomic; the
        leftover temporaries are removed by the next command)."""
        pool, self._pool = self._pool, None
        if pool is None:
            return
        processes = list((getattr(pool, "_processes", None) or {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for process in processes:
            if process.is_alive():
                process.kill()
        for process in processes:
            process.join(timeout=5)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def run_units(self, stage: Stage, units: list[Unit], store: StateStore, report: StageReport) -> None:
        if not units:
            return
        spec = StageSpec.of(stage)
        results = self._results(spec, units)
        try:
            for unit, outcome, why, attempts in track(results, stage.name, total=len(units)):
                if outcome is None:
                    record_lost(unit, store, report, why, attempts)
                else:
                    record_outcome(unit, outcome, store, report)
        except BaseException:
            results.close()
            self._discard_pool()  # a storage fault or an interrupt: nothing more runs
            raise

    def _results(self, spec: StageSpec, units: list[Unit]) -> Iterator[tuple[Unit, UnitOutcome | None, str, int]]:
        """(unit, outcome) as units finish; (unit, None, why, attempts) for one whose worker died too often."""
        attempts = {u.id: 0 for u in units}
        queue = list(units)
        first = True
        while queue:
            pool = self._get_pool()
            futures: dict[Future, Unit] = {}
            for unit in queue:
                if first:
                    faults.checkpoint("before-work")
                attempts[unit.id] += 1
                futures[pool.submit(execute_unit, spec, unit.id, unit.fingerprint)] = unit
            first, queue, broken = False, [], ""
            pending = set(futures)
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for future in done:
                    unit = futures[future]
                    try:
                        outcome = future.result()
                    except BrokenProcessPool as exc:
                        broken = str(exc) or "a worker process died"
                        if attempts[unit.id] > self.retries:
                            yield unit, None, broken, attempts[unit.id]
                        else:
                            queue.append(unit)
                        continue
                    except Exception as exc:  # noqa: BLE001 - e.g. a result that could not be sent back
                        outcome = UnitOutcome(unit.id, FAILED, 0.0, error=f"{type(exc).__name__}: {exc}")
                    yield unit, outcome, "", attempts[unit.id]
            if broken:
                self._discard_pool()
                queue.sort(key=lambda u: units.index(u))
