"""The driver's side of units that ran in other processes: replay their logs, record them, stop on storage faults."""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

from ..runner import finish_unit
from ..state import FAILED
from .worker import STORAGE, UnitOutcome

if TYPE_CHECKING:
    from ..runner import StageReport, Unit
    from ..state import StateStore


def replay_logs(outcome: UnitOutcome) -> None:
    """The unit's log lines, through the driver's handlers (console and the run's log file), tagged with
    the unit id and the worker (host:pid)."""
    for level, name, text in outcome.logs:
        logger = logging.getLogger(name)
        if logger.isEnabledFor(level):
            logger.handle(logging.makeLogRecord({
                "name": name, "levelno": level, "levelname": logging.getLevelName(level),
                "msg": f"[{outcome.unit_id} @ {outcome.worker}] {text}", "args": None,
            }))


def record_outcome(unit: Unit, outcome: UnitOutcome, store: StateStore, report: StageReport,
                   attempts: int = 1) -> None:
    """Record a returned unit (with the node and worker it ran on, and its attempts); a storage fault is
    raised (the runner stops the stage on it)."""
    replay_logs(outcome)
    if outcome.status == STORAGE:
        raise outcome.storage  # type: ignore[misc]
    finish_unit(unit, store, report, outcome.status, outcome.seconds, outputs=outcome.outputs,
                summary=outcome.summary, error=outcome.error,
                where={"node": outcome.node or None, "worker": outcome.worker or None, "attempts": attempts})


def record_lost(unit: Unit, store: StateStore, report: StageReport, why: str, attempts: int) -> None:
    """A unit whose worker died on every attempt: a failure of this unit (the others go on)."""
    finish_unit(unit, store, report, FAILED, 0.0, error=f"worker lost on all {attempts} attempt(s): {why}",
                where={"node": None, "worker": None, "attempts": attempts})
