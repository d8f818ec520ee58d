"""Stages chained per sequence: a sequence's next stage starts as soon as its own previous unit is done.

``run_stage`` runs one stage to the end before the next begins. For a chain of per-sequence stages
(features -> match -> sync -> refine) that leaves workers idle behind the slowest sequence of each stage
and gives no finished sequence until the last stage starts. ``run_chain`` plans the first stage, and
plans a sequence's unit of stage k + 1 (``Stage.plan_sequence``) when its units of stage k have finished
(done, skipped as up to date, or failed: the next stage decides what a failed upstream means, the
estimator stages skip the sequence). Ready units go to the executor deepest stage first, so with one
worker a sequence runs through the whole chain before the next one starts, and with N workers N
sequences move through it side by side.

The runner's guarantees hold unit by unit: skip what is done, record only after the outputs are durable,
a failure is recorded for its sequence and the rest go on, a storage fault stops the command. A stage's
``finish`` runs once all of its units are over, in chain order; chained stages must therefore not read
what an upstream stage's ``finish`` writes (the estimator stages have none).
"""

from __future__ import annotations

import heapq
import itertools
import json
import logging
from typing import TYPE_CHECKING

from . import faults
from .fingerprint import to_plain
from .layout import RunLayout
from .runner import Stage, StageReport, Unit, plan_order, stop_on_storage_fault, unit_state, unplannable_unit
from .state import StateStore

if TYPE_CHECKING:
    from .executors import Executor

log = logging.getLogger("syncpose.pipeline")


class _Chain:
    def __init__(self, stages: list[Stage], store: StateStore, force: bool) -> None:
        self.stages = stages
        self.store = store
        self.force = force
        self.reports = [StageReport(s.name) for s in stages]
        self.planned: list[list[Unit]] = [[] for _ in stages]
        self.remaining: dict[tuple[int, str], int] = {}
        self.ready: list[tuple[int, int, int, int, Unit]] = []  # (-stage, sequence order, tie, stage, unit)
        self.order: dict[str, int] = {}
        self.tie = itertools.count()
        self.known = 0  # units planned so far (the progress bar's total grows with them)

    def enter(self, k: int, sequence: str, units: list[Unit]) -> None:
        """Stage k's units of ``sequence``: skip those up to date, queue the rest; move on when none is left."""
        self.planned[k].extend(units)
        todo = []
        for unit in units:
            if unit_state(self.store, unit) == "done" and not self.force:
                log.info("Skipping %s: nothing changed", unit.id)
                self.reports[k].skipped.append(unit.id)
            else:
                todo.append(unit)
        self.known += len(todo)
        if not todo:
            self.advance(k + 1, sequence)
            return
        self.remaining[(k, sequence)] = len(todo)
        rank = self.order.setdefault(sequence, len(self.order))
        for unit in todo:
            heapq.heappush(self.ready, (-k, rank, next(self.tie), k, unit))

    def advance(self, k: int, sequence: str) -> None:
        if k >= len(self.stages):
            return
        stage = self.stages[k]
        try:
            units = stage.plan_sequence(sequence)
        except Exception as exc:  # noqa: BLE001 - an unreadable input fails its sequence only
            units = [unplannable_unit(stage.name, sequence, exc)]
        self.enter(k, sequence, units)

    def finished(self, k: int, unit: Unit) -> None:
        key = (k, unit.sequence)
        self.remaining[key] -= 1
        if self.remaining[key] == 0:
            del self.remaining[key]
            self.advance(k + 1, unit.sequence)


def run_chain(stages: list[Stage], layout: RunLayout, force: bool = False,
              executor: Executor | None = None) -> list[StageReport]:
    """Run ``stages`` (each planned per sequence) as a pipeline per sequence; one report per stage."""
    from stages.common.progress import progress_session

    if executor is None:
        from .executors.local import LocalExecutor

        executor = LocalExecutor()
    store = StateStore(layout)
    for stage in stages:
        log.info("%s config: %s", stage.name, json.dumps(to_plain(stage.effective_config()), sort_keys=True))
        stage.prepare()
    chain = _Chain(stages, store, force)
    index = {id(stage): k for k, stage in enumerate(stages)}
    first: dict[str, list[Unit]] = {}
    for unit in stages[0].plan():
        first.setdefault(unit.sequence, []).append(unit)
    executor.expect(len(first))  # sequences that can move through the chain side by side
    capacity = max(1, executor.capacity)
    description = " -> ".join(s.name for s in stages)
    try:
        try:
            for sequence, units in first.items():
                chain.enter(0, sequence, units)
            with progress_session() as progress:
                task = progress.add_task(description, total=chain.known)
                while True:
                    while chain.ready and executor.in_flight() < capacity:
                        _, _, _, k, unit = heapq.heappop(chain.ready)
                        executor.submit(stages[k], unit, store, chain.reports[k])
                    if executor.in_flight() == 0:
                        break
                    stage, unit = executor.wait_one()
                    chain.finished(index[id(stage)], unit)
                    progress.update(task, total=chain.known, advance=1)
                progress.remove_task(task)
        except BaseException:
            executor.abandon()
            raise
        finally:
            for k, report in enumerate(chain.reports):
                plan_order(report, chain.planned[k])
        for stage, report in zip(stages, chain.reports):
            faults.checkpoint("before-finish")
            stage.finish(report)
            log.info(report.line())
    except OSError as exc:  # StorageError included
        stop_on_storage_fault(exc, chain.reports, layout)
    return chain.reports
