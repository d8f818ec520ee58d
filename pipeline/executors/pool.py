"""A local process pool (``--jobs N``): units of a stage run N at a time in worker processes.

Workers come from a ``forkserver`` (``concurrent.futures.ProcessPoolExecutor``): a clean single-threaded
process forks them, so they inherit none of the driver's threads, locks, progress display or torch/OpenMP
thread pools (forking the driver itself after planning would inherit all of those). Each worker gets the
unit's id with the stage as picklable data (:class:`~pipeline.executors.spec.StageSpec`), builds and plans
the stage once per process, and runs the unit; the driver records it. The same path serves Ray, so one
mechanism is tested by both.

A worker that dies (SIGKILL, OOM) breaks the whole pool in ``concurrent.futures``: once every unit that
was in flight in it has come back broken, a fresh pool takes them again (each up to ``retries`` more
times, recorded as failed after that) together with the units submitted meanwhile.
"""

from __future__ import annotations

import multiprocessing
import os
from dataclasses import dataclass
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import TYPE_CHECKING

from .. import faults
from . import Executor
from .remote import record_lost, record_outcome
from .spec import StageSpec
from .worker import FAILED, UnitOutcome, execute_unit, init_pool_worker

if TYPE_CHECKING:
    from ..runner import Stage, StageReport, Unit
    from ..state import StateStore


THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
#: What the forkserver imports once, so that every worker forked from it starts with it: the steps, and the
#: stage code their units run (torch, syncmatch, scipy, pycolmap), which the steps import only inside the
#: units' work so that the driver does not.
PRELOAD = ("pipeline.executors.worker", "pipeline.steps", "pipeline.steps.estimate_steps",
           "stages.features.extract", "stages.match.match", "stages.sync.sync", "stages.refine.refine",
           "stages.refine.pass_choice", "stages.export.export")
#: For commands whose units need none of that (ingest, export, evaluate): a forkserver importing torch,
#: syncmatch and scipy would only delay their first unit by the seconds those imports take.
LIGHT_PRELOAD = ("pipeline.executors.worker", "pipeline.steps")


def _start_forkserver(threads: int) -> None:
    """Start the forkserver (once per process) with ``threads`` BLAS/OpenMP threads in its environment
    where the user set none: the libraries read them when the preloaded modules import them, and every
    worker forked from it inherits them (N workers x all cores each would only fight over the cores)."""
    from multiprocessing import forkserver

    saved = {k: os.environ.get(k) for k in THREAD_VARIABLES}
    for key in THREAD_VARIABLES:
        os.environ.setdefault(key, str(threads))
    try:
        forkserver.ensure_running()
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


@dataclass
class _Job:
    stage: Stage
    spec: StageSpec
    unit: Unit
    store: StateStore
    report: StageReport
    attempts: int = 0


class ProcessPool(Executor):
    name = "local"

    def __init__(self, jobs: int, retries: int = 3, cpu_budget: int = 1, preload: tuple[str, ...] = PRELOAD) -> None:
        self.jobs = jobs
        self.retries = retries
        self.cpu_budget = cpu_budget  # cores per worker (stages.common.cpus; and its BLAS/OpenMP threads)
        self.preload = preload  # what the forkserver imports (once per process: the first pool's list holds)
        self._pool: ProcessPoolExecutor | None = None
        self._futures: dict[Future, _Job] = {}
        self._waiting: list[_Job] = []  # for the next pool, while the current one is broken
        self._broken = ""
        self._specs: dict[int, tuple[Stage, StageSpec]] = {}

    @property
    def capacity(self) -> int:
        return self.jobs

    def describe(self) -> str:
        return f"local process pool, {self.jobs} jobs"

    def _get_pool(self) -> ProcessPoolExecutor:
        if self._pool is None:
            context = multiprocessing.get_context("forkserver")
            context.set_forkserver_preload(list(self.preload))
            _start_forkserver(self.cpu_budget)
            self._pool = ProcessPoolExecutor(self.jobs, mp_context=context, initializer=init_pool_worker,
                                             initargs=(os.getpid(), self.cpu_budget))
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
        self.sweep_lost()

    def _spec(self, stage: Stage) -> StageSpec:
        cached = self._specs.get(id(stage))
        if cached is None or cached[0] is not stage:
            cached = (stage, StageSpec.of(stage))
            self._specs[id(stage)] = cached
        return cached[1]

    def _start(self, job: _Job) -> None:
        job.attempts += 1
        future = self._get_pool().submit(execute_unit, job.spec, job.unit.id, job.unit.fingerprint, job.unit.sequence)
        self._futures[future] = job

    def submit(self, stage: Stage, unit: Unit, store: StateStore, report: StageReport) -> None:
        job = _Job(stage, self._spec(stage), unit, store, report)
        faults.checkpoint("before-work")
        if self._broken:
            self._waiting.append(job)
            return
        try:
            self._start(job)
        except BrokenProcessPool as exc:  # a worker died since the last wait: the pool takes nothing now
            job.attempts -= 1
            self._broken = str(exc) or "a worker process died"
            self._waiting.append(job)

    def in_flight(self) -> int:
        return len(self._futures) + len(self._waiting)

    def abandon(self) -> None:
        self._futures.clear()
        self._waiting.clear()
        self._broken = ""
        self._discard_pool()

    def _restart_if_broken(self) -> None:
        """Once the broken pool has nothing more to return, a fresh one takes the waiting units."""
        if self._broken and not self._futures:
            self._discard_pool()
            self._broken = ""
            waiting, self._waiting = self._waiting, []
            for job in waiting:
                self._start(job)

    def wait_one(self) -> tuple[Stage, Unit]:
        try:
            while True:
                self._restart_if_broken()
                if not self._futures:
                    raise RuntimeError("wait_one with no unit in flight")
                done, _ = wait(list(self._futures), return_when=FIRST_COMPLETED)
                future = min(done, key=lambda f: f"{self._futures[f].unit.id}")
                job = self._futures.pop(future)
                try:
                    outcome = future.result()
                except BrokenProcessPool as exc:
                    self._broken = str(exc) or "a worker process died"
                    self.note_lost(job.store)
                    if job.attempts > self.retries:
                        record_lost(job.unit, job.store, job.report, self._broken, job.attempts)
                        return job.stage, job.unit
                    self._waiting.append(job)
                    continue
                except Exception as exc:  # noqa: BLE001 - e.g. a result that could not be sent back
                    outcome = UnitOutcome(job.unit.id, FAILED, 0.0, error=f"{type(exc).__name__}: {exc}")
                record_outcome(job.unit, outcome, job.store, job.report, job.attempts)
                return job.stage, job.unit
        except BaseException:
            self.abandon()  # a storage fault or an interrupt: nothing more runs
            raise
