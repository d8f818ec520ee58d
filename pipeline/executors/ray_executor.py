"""Units as Ray tasks (``--executor ray``): on a local Ray instance, or on a cluster (``--ray-address``).

Ray is imported only here, only when asked for. Without an address the command starts a local instance
(``--jobs N`` CPUs, all cores by default; no dashboard) and shuts it down at the end; with ``auto`` or
``HOST:PORT`` it joins that cluster and leaves it running.

Each unit is one task: ``execute_unit(spec, unit id, fingerprint)`` with the stage's resource request
(``Stage.resources()``: CPUs, and a GPU when the stage wants one and the cluster has one) and
no Ray-side retries: when a task's worker process or node dies, the driver starts the unit again (up to
``retries`` times, each logged, the count kept in the completion record with the node that finally ran
it); a unit's own errors come back as a failed outcome and are not retried. The stage spec is put in the
object store once per stage. Before the first unit, every node is checked (:mod:`.nodecheck`): the same
syncpose version and sources as the driver, and the dataset root and run directory visible at the same
paths; a node that differs is an error naming it, and nothing runs. Tasks write their outputs on that
shared filesystem and return the paths; the driver writes the completion records.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from .. import faults
from . import RAY_INSTALL, Executor, ExecutorUnavailable
from .remote import record_lost, record_outcome
from .nodecheck import node_facts
from .spec import StageSpec
from .worker import execute_unit

if TYPE_CHECKING:
    from ..runner import Stage, StageReport, Unit
    from ..state import StateStore

log = logging.getLogger("syncpose.pipeline")


class NodeMismatch(ExecutorUnavailable):
    """A node of the cluster runs another syncpose or does not see the run's folders (checked at start-up)."""


def import_ray() -> Any:
    try:
        import ray
    except ImportError as exc:
        raise ExecutorUnavailable(f"--executor ray needs Ray, which is not installed: {RAY_INSTALL}") from exc
    return ray


@dataclass
class _Job:
    stage: Stage
    unit: Unit
    store: StateStore
    report: StageReport
    attempts: int = 0


class RayExecutor(Executor):
    name = "ray"

    def __init__(self, address: str | None = None, num_cpus: int | None = None, retries: int = 3,
                 init_options: dict[str, Any] | None = None, probe_timeout_s: float = 120.0) -> None:
        self.address = address
        self.num_cpus = num_cpus
        self.retries = retries
        self.init_options = dict(init_options or {})
        self.probe_timeout_s = probe_timeout_s
        self._ray: Any = None
        self._task: Any = None
        self._probe: Any = None
        self._started = False
        self._refs: dict[Any, _Job] = {}
        self._stages: dict[int, tuple[Stage, Any, Any]] = {}
        self._checked: set[tuple[str, tuple[str, ...]]] = set()  # (node id, paths) that passed the check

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
        self._probe = ray.remote(node_facts)
        return ray

    def close(self) -> None:
        self.sweep_lost()
        if self._ray is not None and self._started:
            self._ray.shutdown()  # a local instance stops; on a cluster the driver disconnects
        self._ray, self._task, self._probe, self._started = None, None, None, False
        self._refs.clear()
        self._stages.clear()
        self._checked.clear()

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

    def check_nodes(self, paths: dict[str, str]) -> None:
        """Run the start-up probe on every node that can take units and has not passed it for these
        ``paths`` (path -> role); raise NodeMismatch naming each node that differs from the driver."""
        from .nodecheck import describe, differences, node_facts

        ray = self._connect()
        key = tuple(paths)
        nodes = [n for n in ray.nodes() if n.get("Alive") and (n.get("Resources", {}).get("CPU", 0) > 0
                                                                or n.get("Resources", {}).get("GPU", 0) > 0)]
        todo = [n["NodeID"] for n in nodes if (n["NodeID"], key) not in self._checked]
        if not todo:
            return
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        expected = node_facts(list(paths))
        refs = {node: self._probe.options(num_cpus=0, max_retries=0, scheduling_strategy=NodeAffinitySchedulingStrategy(
            node, soft=False)).remote(list(paths)) for node in todo}
        problems = []
        for node, ref in refs.items():
            try:
                facts = ray.get(ref, timeout=self.probe_timeout_s)
            except ray.exceptions.GetTimeoutError:
                problems.append(f"node {node}: did not answer the start-up check in {self.probe_timeout_s:g} s")
                ray.cancel(ref, force=True)
                continue
            except ray.exceptions.RayError as exc:  # e.g. syncpose cannot even be imported there
                problems.append(f"node {node}: the start-up check failed there: {_first_line(exc)}")
                continue
            found = differences(expected, facts, paths)
            if found:
                problems.append(f"{describe(facts)}: " + "; ".join(found))
            else:
                self._checked.add((node, key))
        if problems:
            raise NodeMismatch("these Ray nodes cannot run units of this run (nothing was run there):\n  "
                               + "\n  ".join(problems))
        log.info("start-up check passed on %d node(s): syncpose %s, the dataset and the run directory visible",
                 len(todo), expected.version)

    def _prepared(self, stage: Stage) -> tuple[Any, Any]:
        """The stage's spec in the object store and its task options, made once per stage (after the
        start-up check of any node not checked yet)."""
        cached = self._stages.get(id(stage))
        if cached is None or cached[0] is not stage:
            ray = self._connect()
            spec = StageSpec.of(stage)
            self.check_nodes({spec.config["root"]: "dataset root", spec.config["run_dir"]: "run directory"})
            # Lost workers and nodes are retried here (see wait_one), so every retry is logged and counted.
            task = self._task.options(num_cpus=stage.resources().cpus, num_gpus=self._gpus(ray, stage),
                                      max_retries=0, retry_exceptions=False)
            cached = (stage, ray.put(spec), task)
            self._stages[id(stage)] = cached
        return cached[1], cached[2]

    def _start(self, job: _Job) -> None:
        spec_ref, task = self._prepared(job.stage)
        job.attempts += 1
        self._refs[task.remote(spec_ref, job.unit.id, job.unit.fingerprint, job.unit.sequence)] = job

    def submit(self, stage: Stage, unit: Unit, store: StateStore, report: StageReport) -> None:
        self._prepared(stage)
        faults.checkpoint("before-work")
        self._start(_Job(stage, unit, store, report))

    def in_flight(self) -> int:
        return len(self._refs)

    def abandon(self) -> None:
        if self._ray is not None:
            for ref in self._refs:
                self._ray.cancel(ref, force=True)
        self._refs.clear()

    def wait_one(self) -> tuple[Stage, Unit]:
        ray = self._connect()
        lost = (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError, ray.exceptions.OutOfMemoryError,
                ray.exceptions.ObjectLostError)
        try:
            while True:
                if not self._refs:
                    raise RuntimeError("wait_one with no unit in flight")
                done, _ = ray.wait(list(self._refs), num_returns=1)
                job = self._refs.pop(done[0])
                try:
                    outcome = ray.get(done[0])
                except lost as exc:  # its worker process or node is gone: run it again elsewhere
                    why = f"{type(exc).__name__}: {_first_line(exc)}"
                    self.note_lost(job.store)
                    if job.attempts > self.retries:
                        record_lost(job.unit, job.store, job.report, why, job.attempts)
                        return job.stage, job.unit
                    log.warning("%s: its worker was lost (%s); running it again (attempt %d of %d)", job.unit.id,
                                why, job.attempts + 1, self.retries + 1)
                    self._start(job)
                    continue
                except ray.exceptions.RayError as exc:  # e.g. unschedulable, or not deserializable on the worker
                    record_lost(job.unit, job.store, job.report, f"{type(exc).__name__}: {_first_line(exc)}",
                                job.attempts)
                    return job.stage, job.unit
                record_outcome(job.unit, outcome, job.store, job.report, job.attempts)
                return job.stage, job.unit
        except BaseException:
            self.abandon()  # a storage fault or an interrupt: nothing more runs
            raise


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _resources(ray: Any) -> str:
    res = ray.cluster_resources()
    return ", ".join(f"{k} {res[k]:g}" for k in ("CPU", "GPU") if k in res) + f" ({len(ray.nodes())} node(s), pid {os.getpid()})"
