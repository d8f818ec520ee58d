"""The local executor: runs the units of each stage, skipping what is done, recording what finished.

A stage plans its units of work (one per sequence, or per sequence and pass); each unit carries the
fingerprint of what it depends on. A unit is skipped when its completion record is ``done`` with the same
fingerprint and its outputs exist; otherwise it runs, its outputs are written atomically, and only then is
its record written. A failing unit is recorded as failed with its error and the other units go on.

A storage fault (:class:`manifests.io.StorageError`: disk full, read-only or unwritable run directory) is
not a failure of one unit: every later write would fail the same way, and recording it would mean more
writes (and, for ingest, dropping the sequence's previous frames). The stage stops at once, records
nothing for the unit, and the error goes up to the command (exit 2). Units finished before stay done;
the rerun after the fault is fixed picks up where it stopped and ends as an uninterrupted run would.

Where the units run is the executor's business (:mod:`pipeline.executors`): one after another in this
process (the default), on a local process pool, or as Ray tasks. Whatever runs them, this module decides
what to skip and the driver alone writes the completion records, after a unit's outputs are durable.
"""

from __future__ import annotations

import errno
import hashlib
import json
import logging
import os
import shutil
import socket
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from manifests import ManifestError
from manifests.io import StorageError, storage_error
from stages.common import InputError

from . import faults
from .fingerprint import to_plain
from .layout import RunLayout, safe_name
from .state import DONE, FAILED, StateStore, UnitRecord

log = logging.getLogger("syncpose.pipeline")

# Raw OSErrors a unit's own writes may raise that can only mean the storage is at fault (EACCES and EIO
# may come from reading an input too: those stay failures of the unit).
RAW_STORAGE_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EROFS)


@dataclass
class UnitResult:
    """What a unit wrote (files or folders) and a few words about it for the log."""

    outputs: list[Path]
    summary: str | None = None


@dataclass
class Unit:
    """One piece of work: a stage applied to one sequence (optionally under a qualifier, e.g. a format)."""

    stage: str
    sequence: str
    fingerprint: str
    work: Callable[[], UnitResult]
    qualifier: str | None = None
    params: dict[str, Any] = field(default_factory=dict)
    on_failure: Callable[[str], None] | None = None  # e.g. ingest records the failed sequence row

    @property
    def id(self) -> str:
        parts = [safe_name(self.stage)]
        if self.qualifier:
            parts.append(safe_name(self.qualifier))
        parts.append(safe_name(self.sequence))
        return "/".join(parts)


@dataclass(frozen=True)
class Resources:
    """What one unit of a stage asks an executor for: CPU cores, and a GPU: ``none``, ``auto`` (one when
    the cluster has GPUs, else the CPU) or ``required`` (never scheduled where there is none)."""

    cpus: float = 1.0
    gpu: str = "none"


class Stage(ABC):
    """A stage of the graph. ``plan`` must be cheap and free of side effects; ``prepare`` may fetch data.

    The constructor's arguments are recorded (``init_args``) so an executor running units in other
    processes can build the same stage there again (see :mod:`pipeline.executors.spec`); a stage needs
    nothing of its own for that.
    """

    name: str = ""
    params: dict[str, Any] = {}

    def __new__(cls, *args: Any, **kwargs: Any) -> Stage:
        self = super().__new__(cls)
        self.init_args = (args, kwargs)
        return self

    def resources(self) -> Resources:
        """What each unit needs where it runs (one CPU core unless a stage says otherwise)."""
        return Resources()

    def prepare(self) -> None:
        """Make the stage's inputs available (download, synthesize); runs before ``plan``, not on dry runs."""

    @abstractmethod
    def plan(self) -> list[Unit]:
        """The stage's units of work with their fingerprints."""

    def plan_sequence(self, sequence: str) -> list[Unit]:
        """The units of one sequence, planned after its upstream units finished (:mod:`pipeline.chain`).
        Stages that can plan one sequence cheaply override this; the default filters the whole plan."""
        return [u for u in self.plan() if u.sequence == sequence]

    def finish(self, report: StageReport) -> None:
        """Gather per-unit outputs into dataset-level manifests and reports."""

    def effective_config(self) -> dict[str, Any]:
        """The settings this stage runs with, logged once per run."""
        return dict(self.params)


@dataclass
class StageReport:
    stage: str
    written: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)  # unit id -> error

    def line(self) -> str:
        return f"{self.stage}: {len(self.written)} written, {len(self.skipped)} skipped, {len(self.failed)} failed"


def unplannable_unit(stage: str, sequence: str, error: Exception, qualifier: str | None = None,
                     params: dict[str, Any] | None = None) -> Unit:
    """A unit whose inputs could not even be read while planning: it fails with that error when run, so
    the problem is recorded for this one sequence and the others still run."""
    text = str(error)

    def work() -> UnitResult:
        raise error

    digest = hashlib.sha256(text.encode()).hexdigest()[:16]
    return Unit(stage, sequence, f"unplannable-{digest}", work, qualifier=qualifier, params=params or {})


def unit_state(store: StateStore, unit: Unit) -> str:
    """``done`` (up to date), ``stale`` (inputs or config changed, or outputs gone), ``failed`` or ``pending``."""
    record = store.read(unit.id)
    if record is None:
        return "pending"
    if record.status == FAILED:
        return "failed"
    if record.fingerprint != unit.fingerprint or not store.outputs_exist(record):
        return "stale"
    return "done"


def run_stage(
    stage: Stage,
    layout: RunLayout,
    force: bool = False,
    dry_run: bool = False,
    on_planned: Callable[[], object] | None = None,
    executor: Any = None,
) -> StageReport:
    """Run every unit of ``stage`` that is not already done; never stops at a failing unit.

    ``on_planned`` runs once the inputs proved readable (after ``plan``), before any unit: the CLI saves
    the run's configuration there, so a mistyped command leaves no configuration behind. ``executor``
    (a :class:`pipeline.executors.Executor`) runs the units; by default one after another in this process.
    """
    store = StateStore(layout)
    log.info("%s config: %s", stage.name, json.dumps(to_plain(stage.effective_config()), sort_keys=True))
    if not dry_run:
        stage.prepare()
    units = stage.plan()
    if on_planned is not None and not dry_run:
        on_planned()
    report = StageReport(stage.name)
    todo: list[Unit] = []
    for unit in units:
        state = unit_state(store, unit)
        if state == "done" and not force:
            log.info("Skipping %s: nothing changed", unit.id)
            report.skipped.append(unit.id)
        else:
            todo.append(unit)
            if dry_run:
                log.info("Would run %s (%s)", unit.id, "forced" if force and state == "done" else state)
    if dry_run:
        log.info("%s (dry run): %d to run, %d up to date", stage.name, len(todo), len(report.skipped))
        return report
    if executor is None:
        from .executors.local import LocalExecutor

        executor = LocalExecutor()
    executor.expect(len(todo))
    try:
        try:
            executor.run_units(stage, todo, store, report)
        finally:
            plan_order(report, units)
        faults.checkpoint("before-finish")
        stage.finish(report)
    except OSError as exc:  # StorageError included
        stop_on_storage_fault(exc, [report], layout)
    log.info(report.line())
    return report


def stop_on_storage_fault(exc: OSError, reports: list[StageReport], layout: RunLayout) -> None:
    """Re-raise ``exc`` (as a StorageError when only storage can cause it) after cleaning up: log what the
    stages had done, remove the temporaries of the interrupted writes."""
    error = _storage_fault(exc, layout.root)
    if error is None:
        raise exc
    log.error("%s stopped: %s", reports[-1].stage if reports else "the command", error)
    removed = remove_stale_temporaries(layout.root)  # a stage's own half-written files, space back
    if removed:
        log.info("removed %d temporary files of the interrupted writes", removed)
    for report in reports:
        log.info("%s before it stopped; finished units are kept, the rest run when the command runs again",
                 report.line())
    if error is exc:
        raise exc
    raise error from exc


def run_unit_here(unit: Unit, store: StateStore, report: StageReport) -> None:
    """Run one unit in this process and record it (the sequential executor's step)."""
    _run_unit(unit, store, report)


def plan_order(report: StageReport, units: list[Unit]) -> None:
    """Units finish in any order on a pool: the report lists them in plan order, as a sequential run does."""
    order = {u.id: k for k, u in enumerate(units)}
    report.written.sort(key=lambda uid: order.get(uid, len(order)))
    report.failed = dict(sorted(report.failed.items(), key=lambda kv: order.get(kv[0], len(order))))


def finish_unit(unit: Unit, store: StateStore, report: StageReport, status: str, seconds: float,
                outputs: list[str] | None = None, summary: str | None = None, error: str | None = None,
                where: dict[str, Any] | None = None) -> None:
    """The driver's half of a unit that ran elsewhere: its record (done only now that the outputs are
    durable), or its failure recorded as the sequential runner records it. ``where``: the record's
    ``node``, ``worker`` and ``attempts``."""
    start = time.perf_counter() - seconds
    if status == FAILED:
        _record_failure(unit, store, report, error or "failed", start, where)
        return
    faults.checkpoint("after-work")
    paths = [store.relative(Path(p)) for p in outputs or []]
    _write_record(unit, store, DONE, start, where, outputs=paths, summary=summary)
    faults.checkpoint("after-record")
    report.written.append(unit.id)
    log.info("%s: %s (%.1f s)", unit.id, summary or "done", seconds)


def classify_unit_error(exc: BaseException, where: Path) -> tuple[str, str | BaseException]:
    """How a unit's exception counts: ``("storage", StorageError)`` stops the command; ``("failed",
    message)`` is recorded for the unit (the same rules as the sequential runner)."""
    if isinstance(exc, StorageError):
        return "storage", exc
    if isinstance(exc, (InputError, ManifestError)):
        return "failed", str(exc)
    fault = _storage_fault(exc, where)
    if fault is not None:
        return "storage", fault
    return "failed", f"{type(exc).__name__}: {exc}"


def _run_unit(unit: Unit, store: StateStore, report: StageReport) -> None:
    start = time.perf_counter()
    faults.checkpoint("before-work")
    try:
        result = unit.work()
    except StorageError:  # the disk, not this unit: stop the stage (see the module docstring)
        raise
    except (InputError, ManifestError) as exc:  # messages already say "<file>: <problem>"
        _record_failure(unit, store, report, str(exc), start)
        return
    except Exception as exc:  # one broken sequence must not stop the others; the error is recorded
        if _storage_fault(exc, store.layout.root) is not None:
            raise  # a full or read-only disk met by a stage's own raw write: the same stop
        log.exception("%s failed unexpectedly", unit.id)
        _record_failure(unit, store, report, f"{type(exc).__name__}: {exc}", start)
        return
    faults.checkpoint("after-work")
    seconds = _write_record(unit, store, DONE, start, outputs=[store.relative(p) for p in result.outputs],
                            summary=result.summary)
    faults.checkpoint("after-record")
    report.written.append(unit.id)
    log.info("%s: %s (%.1f s)", unit.id, result.summary or "done", seconds)


def _storage_fault(exc: BaseException, where: Path) -> StorageError | None:
    """``exc`` as a StorageError when it is one, or a raw OSError only storage causes (a write that did
    not go through manifests.io, e.g. a stage's own binary arrays; named by its file, else ``where``)."""
    if isinstance(exc, StorageError):
        return exc
    if isinstance(exc, OSError) and exc.errno in RAW_STORAGE_ERRNOS:
        return storage_error(exc.filename or where, exc)
    return None


def _record_failure(unit: Unit, store: StateStore, report: StageReport, error: str, start: float,
                    where: dict[str, Any] | None = None) -> None:
    log.error("%s failed: %s", unit.id, error)
    if unit.on_failure is not None:
        try:
            unit.on_failure(error)
        except StorageError:  # the failure cannot be recorded: stop, it is retried on the next run
            raise
        except Exception:  # recording the failure must not hide the original error
            log.exception("%s: could not record the failure", unit.id)
    _write_record(unit, store, FAILED, start, where, error=error)
    report.failed[unit.id] = error


def this_process() -> dict[str, Any]:
    """Where a unit run in this process ran: the host (as its node) and host:pid."""
    host = socket.gethostname()
    return {"node": host, "worker": f"{host}:{os.getpid()}", "attempts": 1}


def _write_record(unit: Unit, store: StateStore, status: str, start: float, where: dict[str, Any] | None = None,
                  **fields: Any) -> float:
    """Write the unit's completion record (the last write of a unit); returns its run time in seconds."""
    seconds = time.perf_counter() - start
    fields.update(where if where is not None else this_process())
    store.write(
        UnitRecord(
            unit=unit.id, stage=unit.stage, sequence=unit.sequence, status=status, fingerprint=unit.fingerprint,
            params=unit.params, finished_at=datetime.now(timezone.utc).isoformat(timespec="seconds"),
            seconds=round(seconds, 3), **fields,
        )
    )
    return seconds


def remove_stale_temporaries(folder: Path) -> int:
    """Delete what a killed atomic write leaves below ``folder``: ``.<name>.<random>.tmp`` files and
    folders and ``.<name>.<random>.old`` folders. Call only while holding the run-directory lock (a
    running command's temporaries look the same). Returns the count."""
    if not folder.exists():
        return 0
    leftovers = [p for pattern in (".*.tmp", ".*.old") for p in folder.rglob(pattern)]
    count = 0
    for path in sorted(leftovers, key=lambda p: len(p.parts)):
        if not path.exists():
            continue  # inside a folder removed just before
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path, ignore_errors=True)
        else:
            path.unlink(missing_ok=True)
        count += 1
    return count
