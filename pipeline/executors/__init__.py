"""Executors: where the units of a stage run. The runner decides what runs; an executor only runs it.

- ``local`` (the default): without ``--jobs``, :class:`~pipeline.executors.auto.AutoExecutor`: a stage (or
  chain of stages) with several sequences runs on a process pool of min(cores, sequences) workers, one with
  a single sequence runs in this process with every core (the features stage then extracts frame chunks
  in parallel); ``--jobs 1``: one unit after another in this process on one core, as the runner always
  did; ``--jobs N`` (N > 1) a local process pool of N workers (:class:`ProcessPool`).
- ``ray``: units as Ray tasks, on a local Ray instance started (and shut down) by the command, or on an
  existing cluster (``--ray-address auto|HOST:PORT``). Ray is an optional extra: ``pip install 'syncpose[ray]'``.

The guarantees do not depend on the executor. Only the driver (the command's own process) reads and
writes completion records: a worker runs the unit's ``work`` (whose writes are atomic) and returns what it
wrote; the driver records the unit as done only after that, or records the failure as the sequential
runner would (the unit's ``on_failure`` runs on the driver too). A storage fault stops the command; a lost
worker (SIGKILL, OOM, a node gone) is retried up to ``retries`` times and recorded as failed after that.

Units are closures over their step, which do not travel between processes. A worker gets the stage as
picklable data instead (:class:`StageSpec`: the step's class, its constructor arguments and the run
configuration as plain data), builds the step again, plans it once per process and runs the unit with the
same id, after checking that its fingerprint is the one the driver planned.
"""

from __future__ import annotations

import enum
import importlib.util
from abc import ABC, abstractmethod
from typing import TYPE_CHECKING

from .spec import StageSpec

if TYPE_CHECKING:
    from ..runner import Stage, StageReport, Unit
    from ..state import StateStore

RAY_INSTALL = "pip install 'syncpose[ray]' (or: pip install 'ray>=2.9')"


class ExecutorKind(str, enum.Enum):
    local = "local"
    ray = "ray"


class ExecutorUnavailable(RuntimeError):
    """The executor asked for cannot run here (Ray not installed, no GPU for a stage that requires one...)."""


class Executor(ABC):
    """Runs the units the runner hands it; ``close`` releases processes or the Ray connection.

    Units are handed over one at a time (``submit``) and come back one at a time (``wait_one``, which
    records the unit through the runner's functions before returning it), so a driver can hand over a
    sequence's next stage as soon as its previous unit is done (:mod:`pipeline.chain`). ``capacity`` is
    how many units usefully run at once; ``abandon`` stops what is in flight (a storage fault, an interrupt).
    """

    name = "executor"

    @property
    def capacity(self) -> int:
        return 1

    def expect(self, parallel: int) -> None:
        """The runner's hint before a stage or chain: at most ``parallel`` units can usefully run side by
        side (its sequences). Nothing is in flight when it is called. Most executors ignore it."""

    @abstractmethod
    def submit(self, stage: Stage, unit: Unit, store: StateStore, report: StageReport) -> None:
        """Start ``unit`` of ``stage`` (or queue it); it is recorded into ``store`` and ``report``."""

    @abstractmethod
    def wait_one(self) -> tuple[Stage, Unit]:
        """Block until a submitted unit has finished and been recorded (done or failed); return it.
        Raises StorageError (stop the command) like the sequential runner."""

    @abstractmethod
    def in_flight(self) -> int:
        """Units submitted and not yet returned by ``wait_one``."""

    def abandon(self) -> None:
        """Drop every unit in flight (their writes are atomic: leftovers are temporaries)."""

    def run_units(self, stage: Stage, units: list[Unit], store: StateStore, report: StageReport) -> None:
        """Run ``units`` (none of them done) of one stage and record each."""
        from stages.common.progress import track

        if not units:
            return
        for unit in units:
            self.submit(stage, unit, store, report)
        try:
            for _ in track(range(len(units)), stage.name):
                self.wait_one()
        except BaseException:
            self.abandon()
            raise

    def close(self) -> None:
        """Release what the executor started (idempotent)."""
        self.sweep_lost()

    def note_lost(self, store: StateStore) -> None:
        """A unit's worker was lost mid-unit: its half-written temporaries stay in ``store``'s run
        directory until :meth:`sweep_lost` (at close, when nothing of this command runs any more)."""
        lost = self.__dict__.setdefault("_lost_roots", set())
        lost.add(store.layout.root)

    def sweep_lost(self) -> None:
        """Remove the temporaries lost workers left (the command still holds the run-directory lock)."""
        import logging

        from ..runner import remove_stale_temporaries

        for root in sorted(self.__dict__.pop("_lost_roots", set())):
            removed = remove_stale_temporaries(root)
            if removed:
                logging.getLogger("syncpose.pipeline").info(
                    "removed %d temporary file(s) left in %s by lost workers", removed, root)

    def describe(self) -> str:
        return self.name

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def ray_available() -> bool:
    return importlib.util.find_spec("ray") is not None


def make_executor(kind: ExecutorKind | str = ExecutorKind.local, jobs: int | None = 1, ray_address: str | None = None,
                  retries: int = 3, light: bool = False) -> Executor:
    """The executor for ``--executor/--jobs/--ray-address/--retries`` (``jobs`` None: chosen per stage from
    the cores and the sequences); raises ExecutorUnavailable for Ray when it is not installed (checked now,
    before any unit runs). ``light``: the command's units need no torch, syncmatch or scipy (ingest, export,
    evaluate), so a local pool's forkserver does not import them (``pool.LIGHT_PRELOAD``)."""
    kind = ExecutorKind(kind)
    if jobs is None:
        if kind is ExecutorKind.local and ray_address is None:
            from stages.common.cpus import available_cores

            from .auto import AutoExecutor

            return AutoExecutor(available_cores(), retries=retries, preload=_preload(light))
        jobs = 1  # Ray: all the CPUs of the instance (a local one) or of the cluster
    elif jobs < 1:
        raise ValueError(f"--jobs must be at least 1, got {jobs}")
    if kind is ExecutorKind.ray:
        if not ray_available():
            raise ExecutorUnavailable(f"--executor ray needs Ray, which is not installed: {RAY_INSTALL}")
        from .ray_executor import RayExecutor

        return RayExecutor(address=ray_address, num_cpus=jobs if jobs > 1 else None, retries=retries)
    if ray_address is not None:
        raise ValueError("--ray-address goes with --executor ray")
    if jobs > 1:
        from .pool import ProcessPool

        return ProcessPool(jobs, retries=retries, preload=_preload(light))
    from .local import LocalExecutor

    return LocalExecutor()


def _preload(light: bool) -> tuple[str, ...]:
    from .pool import LIGHT_PRELOAD, PRELOAD

    return LIGHT_PRELOAD if light else PRELOAD


__all__ = ["Executor", "ExecutorKind", "ExecutorUnavailable", "StageSpec", "make_executor", "ray_available",
           "RAY_INSTALL"]
