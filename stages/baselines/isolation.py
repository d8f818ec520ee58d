"""Running a baseline in its own process, so a segfault, a hang or an abort in native code is contained.

``run_isolated`` starts ``python -m stages.baselines.worker`` in a new process group, waits at most the time
limit, and always returns an :class:`IsolatedRun`: a result, or a failure with its reason -- a crash (the
signal that killed it), a hang past the limit (the whole process group is killed), a Python error, a
missing optional dependency (``skipped``), or a partial or unreadable result file. Never an exception.
Native libraries' console output goes to a log file beside the result (``<out>.log``).
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .registry import unavailable_reason
from .types import BaselineConfig, BaselineResult

log = logging.getLogger("syncpose.baselines")

PROJECT_ROOT = Path(__file__).resolve().parents[2]  # holds the stages/ package
LOG_TAIL_CHARS = 2000

OK, FAILED, SKIPPED = "ok", "failed", "skipped"


@dataclass
class IsolatedRun:
    """status: "ok", "failed" or "skipped"; reason: why it is not ok (None when ok)."""

    method: str
    status: str
    reason: str | None = None
    result: BaselineResult | None = None
    seconds: float = 0.0
    log_path: Path | None = None
    details: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status == OK


def error_path(out_path: Path) -> Path:
    return out_path.with_name(out_path.name + ".error.json")


def log_path_for(out_path: Path) -> Path:
    return out_path.with_name(out_path.name + ".log")


def write_result(result: BaselineResult, out_path: Path) -> Path:
    """Write a result as .npz atomically (temporary file in the same folder, then rename)."""
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_path.with_name(f".{out_path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as fh:
        np.savez(fh, world_from_cam=result.world_from_cam, info=np.array(json.dumps(result.info, default=str)),
                 runtime_s=np.array(result.runtime_s))
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, out_path)
    return out_path


def read_result(out_path: Path) -> BaselineResult:
    """Raises ValueError (or OSError) for a missing, truncated or malformed file."""
    with np.load(out_path, allow_pickle=False) as data:
        return BaselineResult(data["world_from_cam"], json.loads(str(data["info"])), float(data["runtime_s"]))


def _tail(path: Path) -> str:
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError:
        return ""
    return text[-LOG_TAIL_CHARS:].strip()


def _signal_name(number: int) -> str:
    try:
        return signal.Signals(number).name
    except ValueError:
        return f"signal {number}"


def _kill_group(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)  # the worker leads its own group: its children die with it
    except ProcessLookupError:
        pass
    proc.wait()


def run_isolated(method: str, frames_path: str | os.PathLike[str], out_path: str | os.PathLike[str],
                 config: BaselineConfig | None = None, time_limit_s: float | None = None,
                 expected_frames: int | None = None) -> IsolatedRun:
    """Run ``method`` on the FRAMES manifest at ``frames_path`` in a worker process; never raises.

    Args:
        out_path: where the worker writes the result (.npz); its log goes to ``<out_path>.log``.
        time_limit_s: wall-clock limit (default ``config.time_limit_s``); past it the worker's process
            group is killed and the run is a failure "timed out".
        expected_frames: the frames the result must cover (rows of the frames table); a result with
            another count is a failure "partial result".
    """
    config = config or BaselineConfig()
    limit = float(config.time_limit_s if time_limit_s is None else time_limit_s)
    out_path, frames_path = Path(out_path), Path(frames_path)
    logfile = log_path_for(out_path)
    start = time.perf_counter()

    def done(status: str, reason: str | None = None, result: BaselineResult | None = None,
             **details: Any) -> IsolatedRun:
        run = IsolatedRun(method, status, reason, result, time.perf_counter() - start,
                          logfile if logfile.exists() else None, details)
        if status != OK:
            log.warning("%s on %s: %s", method, frames_path.name, reason)
        return run

    try:
        skipped = unavailable_reason(method)
    except KeyError as exc:
        return done(FAILED, str(exc))
    if skipped:
        return done(SKIPPED, skipped)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    for stale in (out_path, error_path(out_path)):
        stale.unlink(missing_ok=True)
    config_path = out_path.with_name(out_path.name + ".config.json")  # kept beside the log: what the run used
    config_path.write_text(json.dumps(config.to_dict(), indent=1), encoding="utf-8")
    env = dict(os.environ)
    inherited = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
    env["PYTHONPATH"] = os.pathsep.join([str(PROJECT_ROOT), os.getcwd(), *inherited])
    if config.num_threads > 0:
        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            env[var] = str(config.num_threads)
    command = [sys.executable, "-m", "stages.baselines.worker", "--method", method, "--frames", str(frames_path),
               "--out", str(out_path), "--config", str(config_path)]
    with open(logfile, "wb") as log_fh:
        try:
            proc = subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=log_fh, stderr=subprocess.STDOUT,
                                    env=env, start_new_session=True)
        except OSError as exc:
            return done(FAILED, f"could not start the worker: {exc}")
        try:
            code = proc.wait(timeout=limit)
        except subprocess.TimeoutExpired:
            _kill_group(proc)
            return done(FAILED, f"timed out after {limit:g} s (killed)", timed_out=True)
        except BaseException:  # KeyboardInterrupt: never leave the worker running
            _kill_group(proc)
            raise
    if code < 0:
        tail = _tail(logfile).splitlines()[-3:]
        log_note = f" (log: {' | '.join(tail)})" if tail else ""
        return done(FAILED, f"crashed: killed by {_signal_name(-code)}{log_note}", signal=-code)
    if code != 0:
        try:
            error = json.loads(error_path(out_path).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            tail = _tail(logfile).splitlines()[-3:]
            return done(FAILED, f"worker exited with code {code}" + (f": {' | '.join(tail)}" if tail else ""))
        status = SKIPPED if error.get("unavailable") else FAILED
        return done(status, error.get("message") or f"worker exited with code {code}")
    try:
        result = read_result(out_path)
    except (OSError, ValueError, KeyError) as exc:
        return done(FAILED, f"partial result: the result file {out_path} is unreadable ({exc})")
    if expected_frames is not None and len(result.world_from_cam) != expected_frames:
        return done(FAILED, f"partial result: {len(result.world_from_cam)} poses for {expected_frames} frames",
                    result=result)
    if result.num_posed == 0:
        return done(FAILED, f"no frame posed ({json.dumps(result.info, default=str)[:300]})", result=result)
    return done(OK, result=result)
