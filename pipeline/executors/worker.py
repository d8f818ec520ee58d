"""What runs in a worker process (pool or Ray): build the stage from its spec, plan it once, run one unit.

A worker never touches completion records. It returns a :class:`UnitOutcome`: what the unit wrote, or why
it failed (classified as the sequential runner does), with the log lines the unit emitted so the driver
can put them in the run's log file under the unit's id.
"""

from __future__ import annotations

import ctypes
import logging
import os
import socket
import sys
import threading
import time
import traceback
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from stages.common import InputError
from manifests import ManifestError

from ..runner import classify_unit_error
from .spec import StageSpec

if TYPE_CHECKING:
    from ..runner import Stage, Unit

log = logging.getLogger("syncpose.pipeline")

DONE, FAILED, STORAGE = "done", "failed", "storage"
_CACHE_SIZE = 8
_planned: OrderedDict[str, tuple[Stage, dict[str, Unit]]] = OrderedDict()  # spec key -> (stage, unit id -> unit)
_in_pool = False


@dataclass
class UnitOutcome:
    unit_id: str
    status: str  # DONE, FAILED or STORAGE
    seconds: float
    outputs: list[str] = field(default_factory=list)  # absolute paths
    summary: str | None = None
    error: str | None = None
    storage: BaseException | None = None  # the StorageError that must stop the command
    logs: list[tuple[int, str, str]] = field(default_factory=list)  # (level, logger name, message)
    worker: str = ""  # host:pid
    node: str = ""  # the Ray node id in a Ray worker, else the host name


def node_id() -> str:
    """The node this process runs on: its Ray node id inside a Ray worker (host names repeat on a test
    cluster and say nothing about which raylet ran a task), else the host name."""
    import sys

    ray = sys.modules.get("ray")
    if ray is not None and ray.is_initialized():
        try:
            return str(ray.get_runtime_context().get_node_id())
        except Exception:  # noqa: BLE001 - a driver-side call outside a task: fall back to the host
            pass
    return socket.gethostname()


class _Capture(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.records: list[tuple[int, str, str]] = []
        self._formatter = logging.Formatter()

    def emit(self, record: logging.LogRecord) -> None:
        try:
            text = record.getMessage()
            if record.exc_info:
                text += "\n" + self._formatter.formatException(record.exc_info)
            self.records.append((record.levelno, record.name, text))
        except Exception:  # noqa: BLE001 - a bad log call must not fail the unit
            self.handleError(record)


def _planned_unit(spec: StageSpec, unit_id: str, fingerprint: str, sequence: str | None) -> Unit | None:
    """The unit from this process's plan of the stage (planned once per process). When the plan is older
    than the unit (a chained stage whose upstream unit finished after this worker planned it), the unit's
    sequence is planned again before the fingerprints are compared."""
    key = spec.key
    if key in _planned:
        _planned.move_to_end(key)
        stage, units = _planned[key]
    else:
        stage = spec.build()
        units = {u.id: u for u in stage.plan()}
        _planned[key] = (stage, units)
        while len(_planned) > _CACHE_SIZE:
            _planned.popitem(last=False)
    unit = units.get(unit_id)
    if sequence is not None and (unit is None or unit.fingerprint != fingerprint):
        units.update({u.id: u for u in stage.plan_sequence(sequence)})
        unit = units.get(unit_id)
    return unit


def _ray_budget() -> None:
    """In a Ray worker, the unit's CPU budget is the CPUs its task was given."""
    import sys

    ray = sys.modules.get("ray")
    if ray is None or not ray.is_initialized():
        return
    try:
        cpus = ray.get_runtime_context().get_assigned_resources().get("CPU", 1.0)
    except Exception:  # noqa: BLE001 - not inside a task
        return
    from stages.common.cpus import set_cpu_budget

    set_cpu_budget(max(1, int(cpus)))


def execute_unit(spec: StageSpec, unit_id: str, fingerprint: str, sequence: str | None = None) -> UnitOutcome:
    """Run the unit ``unit_id`` (of ``sequence``) of the stage ``spec`` describes; never raises for the
    unit's own errors."""
    start = time.perf_counter()
    worker = f"{socket.gethostname()}:{os.getpid()}"
    node = node_id()
    capture = _Capture()
    logger = logging.getLogger("syncpose")
    saved = (logger.level, logger.propagate)
    logger.addHandler(capture)
    logger.setLevel(logging.DEBUG)
    logger.propagate = False

    def outcome(status: str, **fields: object) -> UnitOutcome:
        return UnitOutcome(unit_id, status, time.perf_counter() - start, logs=capture.records, worker=worker,
                           node=node, **fields)  # type: ignore[arg-type]

    try:
        try:
            unit = _planned_unit(spec, unit_id, fingerprint, sequence)
        except Exception as exc:  # noqa: BLE001 - planning failed here though it worked on the driver
            log.exception("%s: the worker could not plan stage %s", unit_id, spec.stage)
            kind, detail = classify_unit_error(exc, spec.run_dir)
            if kind == STORAGE:
                return outcome(STORAGE, storage=detail)
            return outcome(FAILED, error=f"the worker could not plan the stage: {detail}")
        if unit is None:
            return outcome(FAILED, error="the worker's plan of the stage has no such unit (did the inputs change "
                                         "while the command ran?)")
        if unit.fingerprint != fingerprint:
            return outcome(FAILED, error=f"the inputs changed while the command ran: planned as {fingerprint}, "
                                         f"the worker sees {unit.fingerprint}; run the command again")
        _set_name("sp-unit")
        _ray_budget()
        try:
            result = unit.work()
        except Exception as exc:  # noqa: BLE001 - classified below as the sequential runner does
            kind, detail = classify_unit_error(exc, spec.run_dir)
            if kind == STORAGE:
                return outcome(STORAGE, storage=detail)
            if not isinstance(exc, (InputError, ManifestError)):
                log.error("%s failed unexpectedly\n%s", unit_id, traceback.format_exc().rstrip())
            return outcome(FAILED, error=str(detail))
        finally:
            _set_name("sp-idle")
        return outcome(DONE, outputs=[str(Path(p).resolve()) for p in result.outputs], summary=result.summary)
    finally:
        logger.removeHandler(capture)
        logger.setLevel(saved[0])
        logger.propagate = saved[1]


# ---- pool workers: die with the driver, show what they do ----------------------------------------------

_PR_SET_NAME, _PR_SET_PDEATHSIG = 15, 1


def _prctl(option: int, arg: object) -> None:
    try:
        ctypes.CDLL(None, use_errno=True).prctl(option, arg, 0, 0, 0)
    except (OSError, AttributeError):  # not Linux: the watchdog thread still ends orphans
        pass


def _set_name(name: str) -> None:
    """The worker's process name (``ps -o comm``): ``sp-unit`` while it runs a unit, ``sp-idle`` between."""
    if _in_pool:
        _prctl(_PR_SET_NAME, ctypes.c_char_p(name.encode()[:15]))


def driver_alive(pid: int) -> bool:
    """Whether process ``pid`` still runs. A SIGKILLed driver stays a zombie until its parent reaps it (a
    parent reading its pipes first, as ``subprocess.run`` does, reaps it only once every writer is gone,
    and the workers are writers): a zombie counts as dead. The forkserver's death does not tell, since it
    lives as long as any worker holds its alive pipe."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        return stat.rsplit(")", 1)[1].split()[0] not in ("Z", "X")
    except FileNotFoundError:
        return False
    except (OSError, IndexError):  # no /proc (not Linux): ask the kernel
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            pass
        return True


def init_pool_worker(driver_pid: int, cpu_budget: int = 1) -> None:
    """Pool worker start-up: a worker must not outlive the driver (a SIGKILLed driver leaves no worker
    writing into a run directory whose lock is free again), so the kernel kills it with its parent (the
    forkserver) and a thread checks the driver itself every half second (:func:`driver_alive`).
    Its units get ``cpu_budget`` cores (torch and OpenCV threads too). Torch is set here only where the
    forkserver preloaded it; a light pool's worker (pool.LIGHT_PRELOAD) that imports it later takes its
    thread count from OMP_NUM_THREADS, which the forkserver's environment holds (pool._start_forkserver)."""
    global _in_pool
    _in_pool = True
    import signal

    import cv2

    from stages.common.cpus import set_cpu_budget

    set_cpu_budget(cpu_budget)
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(cpu_budget)
    cv2.setNumThreads(cpu_budget)

    _prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    _set_name("sp-idle")

    def watch() -> None:
        while True:
            time.sleep(0.5)
            if not driver_alive(driver_pid):
                os._exit(1)

    threading.Thread(target=watch, name="driver-watch", daemon=True).start()
