"""Units as Ray tasks (``--executor ray``): on a local Ray instance, or on a cluster (``--ray-address``).

Ray is imported only here, only when asked for. Without an address the command starts a local instance
(``--jobs N`` CPUs, all cores by default; no dashboard) and shuts it down at the end; with ``auto`` or
``HOST:PORT`` it joins that cluster and leaves it running.

Each unit is one task: ``execute_unit(spec, unit id, fingerprint)`` with the stage's resource request
(``Stage.resources()``: CPUs, and a GPU when the stage wants one and the cluster has one) and
``max_retries`` for lost workers (Ray reruns the task when its worker process or node dies; a unit's own
errors come back as a failed outcome and are not retried). The stage spec is put in the object store
once per stage. Every node needs the same syncpose version installed and the run directory (and the
dataset root) on a shared filesystem at the same path: tasks write their outputs there and return the
paths; the driver writes the completion records.
"""

from __future__ import annotations

import logging
import os
from typing import TYPE_CHECKING, Any

from .. import faults
from . import RAY_INSTALL, Executor, ExecutorUnavailable
from .remote import record_lost, record_outcome
from .spec import StageSpec
from .worker import execute_unit

if TYPE_CHECKING:
    from ..runner import Stage, StageReport, Unit
    from ..state import StateStore

log = logging.getLogger("syncpose.pipeline")


def import_ray() -> Any:
    try:
        import ray
    except ImportError as exc:
        raise ExecutorUnavailable(f"--executor ray needs Ray, which is not installed: {RAY_INSTALL}") from exc
    return ray


class RayExecutor(Executor):
    name = "ray"

    def __init__(self, address: str | None = None, num_cpus: int | None = None, retries: int = 3,
                 init_options: dict[str, Any] | None = None) -> None:
        self.address = address
        self.num_cpus = num_cpus
        self.retries = retries
        self.init_options = dict(init_options or {})
        self._ray: Any = None
        self._task: Any = None
        self._started = False
        self._refs: dict[Any, tuple[Stage, Unit, StateStore, StageReport]] = {}
        self._stages: dict[int, tuple[Stage, Any, Any]] = {}

    def describe(self) -> str:
        return f"ray at {self.address}" if self.address else f"ray, local instance ({self.num_cpus or 'all'} CPUs)"

    def _connect(self) -> Any:
        if self._ray is not None:
            return self._ray
        ray = import_ray()
        if not ray.is_initialized():
            # Workers inherit the driver's environment on a local instance: keep the thread settings.
            if self.address:
                ray.init(address=self.address, log_to_driver=True, **self.init_options)
                log.info("joined the Ray cluster at %s: %s", self.address, _resources(ray))
            else:
                ray.init(num_cpus=self.num_cpus, include_dashboard=False, _node_ip_address="127.0.0.1",
                         log_to_driver=True, **self.init_options)
                log.info("started a local Ray instance: %s", _resources(ray))
            self._started = True
        self._ray = ray
        self._task = ray.remote(execute_unit)
        return ray

    def close(self) -> None:
        if self._ray is not None and self._started:
            self._ray.shutdown()  # a local instance stops; on a cluster the driver disconnects
        self._ray, self._task, self._started = None, None, False
        self._refs.clear()
        self._stages.clear()

    def _gpus(self, ray: Any, stage: Stage) -> float:
        want = stage.resources().gpu
        if want == "none":
            return 0.0
        have = ray.cluster_resources().get("GPU", 0.0)
        if want == "required" and have <= 0:
            raise ExecutorUnavailable(f"stage {stage.name} requires a GPU and the Ray cluster has none")
        return 1.0 if have > 0 else 0.0

    @property
    def capacity(self) -> int:
        ray = self._connect()
        return max(1, int(ray.cluster_resources().get("CPU", 1)))

    def _prepared(self, stage: Stage) -> tuple[Any, Any]:
        """The stage's spec in the object store and its task options, made once per stage."""
        cached = self._stages.get(id(stage))
        if cached is None or cached[0] is not stage:
            ray = self._connect()
            task = self._task.options(num_cpus=stage.resources().cpus, num_gpus=self._gpus(ray, stage),
                                      max_retries=self.retries, retry_exceptions=False)
            cached = (stage, ray.put(StageSpec.of(stage)), task)
            self._stages[id(stage)] = cached
        return cached[1], cached[2]

    def submit(self, stage: Stage, unit: Unit, store: StateStore, report: StageReport) -> None:
        spec_ref, task = self._prepared(stage)
        faults.checkpoint("before-work")
        self._refs[task.remote(spec_ref, unit.id, unit.fingerprint, unit.sequence)] = (stage, unit, store, report)

    def in_flight(self) -> int:
        return len(self._refs)

    def abandon(self) -> None:
        if self._ray is not None:
            for ref in self._refs:
                self._ray.cancel(ref, force=True)
        self._refs.clear()

    def wait_one(self) -> tuple[Stage, Unit]:
        ray = self._connect()
        try:
            done, _ = ray.wait(list(self._refs), num_returns=1)
            stage, unit, store, report = self._refs.pop(done[0])
            try:
                outcome = ray.get(done[0])
            except (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError,
                    ray.exceptions.OutOfMemoryError, ray.exceptions.TaskUnschedulableError) as exc:
                record_lost(unit, store, report, f"{type(exc).__name__}: {exc}", self.retries + 1)
                return stage, unit
            except ray.exceptions.RayError as exc:  # e.g. the task could not be deserialized on the worker
                record_lost(unit, store, report, f"{type(exc).__name__}: {exc}", 1)
                return stage, unit
            record_outcome(unit, outcome, store, report)
            return stage, unit
        except BaseException:
            self.abandon()  # a storage fault or an interrupt: nothing more runs
            raise


def _resources(ray: Any) -> str:
    res = ray.cluster_resources()
    return ", ".join(f"{k} {res[k]:g}" for k in ("CPU", "GPU") if k in res) + f" ({len(ray.nodes())} node(s), pid {os.getpid()})"
