"""Executors: `annotate` on a process pool (--jobs 2) and on a local Ray instance (2 CPUs, loopback) gives the
manifests and exported files of a sequential run, also when a worker is SIGKILLed mid-unit (retried) and when
the driver is SIGKILLed mid-run (the rerun skips what finished); the run-directory lock still holds.

Every run is a subprocess with one BLAS/OpenMP thread, so the runs being compared have the same numerics."""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pyarrow as pa
import pytest

from pipeline.lock import RunDirLock
from stages.common.cpus import available_cores
from stages.synth import family_config, write_sequence

from .helpers import REPO, cli, cli_subprocess, manifest_tables

HAS_RAY = importlib.util.find_spec("ray") is not None
needs_ray = pytest.mark.skipif(not HAS_RAY, reason="Ray is not installed (pip install 'syncpose[ray]'); "
                                                   "the Ray executor tests need a local Ray instance")
THREADS = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _comparable(tables: dict[str, pa.Table]) -> dict[str, pa.Table]:
    """Drop what legitimately differs between two runs: run times and the absolute store folder."""
    return {name: t.drop_columns([c for c in ("runtime_s", "store", "trajectory") if c in t.column_names])
            for name, t in tables.items()}


def _exports(run: Path) -> dict[str, bytes]:
    """Every exported file but the run-time ones (ETH3D's <seq>_runtime.txt holds a measured time)."""
    return {p.relative_to(run).as_posix(): p.read_bytes() for p in sorted((run / "exports").rglob("*"))
            if p.is_file() and not p.name.endswith("_runtime.txt")}


def _annotate(root: Path, run: Path, *extra: str, env: dict[str, str] | None = None):  # noqa: ANN202
    return cli_subprocess("annotate", "--dataset", "folder", "--root", root, "--run-dir", run, "--formats", "tum,colmap",
                          "--no-finetune", *extra, env={**THREADS, **(env or {})}, timeout=300)


def _assert_same(run: Path, reference: tuple[dict[str, pa.Table], dict[str, bytes]]) -> None:
    tables, exports = reference
    got = _comparable(manifest_tables(run))
    assert sorted(got) == sorted(tables)
    for name, table in tables.items():
        assert got[name].equals(table), name
    assert _exports(run) == exports
    assert not list(run.rglob(".*.tmp"))


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("executors") / "data"
    for k, name in enumerate(("easy_a", "easy_b")):
        write_sequence(root / name, family_config("easy", num_frames=8, width=160, height=120), 7 + k)
    return root


@pytest.fixture(scope="module")
def reference(root: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, pa.Table], dict[str, bytes]]:
    run = tmp_path_factory.mktemp("executors_ref") / "run"
    done = _annotate(root, run, "--jobs", "1")
    assert done.returncode == 0, done.stderr[-3000:]
    return _comparable(manifest_tables(run)), _exports(run)


class _KillOnce:
    """Watches /proc and SIGKILLs the first process ``match(pid)`` picks (a worker busy with a unit)."""

    def __init__(self, match: Callable[[int], bool]) -> None:
        self.match, self.killed, self._stop = match, None, threading.Event()
        self._thread = threading.Thread(target=self._watch, daemon=True)

    def _watch(self) -> None:
        while not self._stop.is_set() and self.killed is None:
            for entry in os.listdir("/proc"):
                if entry.isdigit() and int(entry) != os.getpid():
                    try:
                        if self.match(int(entry)):
                            os.kill(int(entry), signal.SIGKILL)
                            self.killed = int(entry)
                            return
                    except (OSError, ValueError):
                        continue
            time.sleep(0.02)

    def __enter__(self) -> _KillOnce:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


def _comm(pid: int) -> str:
    return Path(f"/proc/{pid}/comm").read_text().strip()


def _cmdline(pid: int) -> str:
    return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")


def test_default_annotate_uses_every_core_and_equals_jobs_1(root: Path, reference, tmp_path: Path) -> None:  # noqa: ANN001
    """No --jobs and no thread settings in the environment: two sequences on a pool of min(cores, 2) workers
    (the pool gives each one BLAS/OpenMP thread), the same bytes as --jobs 1; the records say which worker
    ran each unit."""
    run = tmp_path / "run"
    env = {k: v for k, v in os.environ.items() if k not in THREADS}
    done = subprocess.run([sys.executable, "-m", "pipeline.cli", "annotate", "--dataset", "folder", "--root", str(root),
                           "--run-dir", str(run), "--formats", "tum,colmap", "--no-finetune"], cwd=REPO,
                          env=dict(env, PYTHONPATH=str(REPO)),
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    _assert_same(run, reference)
    records = [json.loads(p.read_text()) for p in (run / "state").rglob("*.json")]
    assert all(r["node"] and r["worker"] and r["attempts"] == 1 for r in records)
    if available_cores() >= 2:
        assert "2 sequences: a process pool of" in done.stderr
        assert len({r["worker"] for r in records}) >= 2  # units ran in more than one process


def test_jobs_2_with_a_worker_killed_mid_unit_equals_sequential(root: Path, reference, tmp_path: Path) -> None:  # noqa: ANN001
    """--jobs 2: the killed worker's unit is retried, the result is a sequential run's, and the workers' own
    log lines reach the run log tagged with their unit."""
    run = tmp_path / "run"
    with _KillOnce(lambda pid: _comm(pid) == "sp-unit") as killer:  # pool workers name themselves while busy
        done = _annotate(root, run, "--jobs", "2")
    assert killer.killed is not None, "no pool worker was seen running a unit"
    assert done.returncode == 0, done.stderr[-3000:]
    _assert_same(run, reference)
    log_text = "".join(p.read_text() for p in (run / "logs").glob("*.log"))
    assert "executor: local process pool, 2 jobs" in log_text
    assert "[features/rootsift-pass0/easy_a @ " in log_text  # a worker's own log line, tagged with the unit


def test_pool_driver_killed_mid_run_leaves_no_worker_and_the_rerun_finishes(root: Path, reference, tmp_path: Path) -> None:  # noqa: ANN001
    """A SIGKILLed driver is a zombie until its parent reaps it, and ``subprocess.run`` reaps only once the
    pipes close: the pool workers must count a zombie driver as dead and exit, or this call would hang."""
    run = tmp_path / "run"
    killed = _annotate(root, run, "--jobs", "2", env={"SYNCPOSE_FAULT": "after-work@5"})
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-3000:]
    resumed = _annotate(root, run, "--jobs", "2")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert resumed.stderr.count("Skipping ") >= 4
    _assert_same(run, reference)


def test_the_run_directory_lock_still_refuses_a_second_writer(root: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    other = RunDirLock(run)
    other.acquire()  # another command writing to the run directory
    try:
        code, out = cli("ingest", "--dataset", "folder", "--root", root, "--run-dir", run, "--jobs", "2")
    finally:
        other.release()
    assert code == 2 and "another syncpose command" in out
    assert not (run / "manifests").exists()


def test_ray_missing_or_bad_options_are_clear_errors(root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import pipeline.executors as executors

    monkeypatch.setattr(executors, "ray_available", lambda: False)
    code, out = cli("ingest", "--dataset", "folder", "--root", root, "--run-dir", tmp_path / "run", "--executor", "ray")
    assert code == 2 and "pip install 'syncpose[ray]'" in out
    code, out = cli("ingest", "--dataset", "folder", "--root", root, "--run-dir", tmp_path / "run2",
                    "--ray-address", "auto")
    assert code == 2 and "--ray-address goes with --executor ray" in out


# make test-slow: in make test, test_multinode's removed node (its busy worker with it) covers a lost Ray worker.
@pytest.mark.slow
@needs_ray
def test_ray_equals_local_when_a_worker_is_killed_mid_unit(root: Path, reference, tmp_path: Path) -> None:  # noqa: ANN001
    """Ray names a busy worker ``ray::execute_unit``: SIGKILL it, the task is retried, the result is the same."""
    run = tmp_path / "run"
    with _KillOnce(lambda pid: _cmdline(pid).startswith("ray::execute_unit")) as killer:
        done = _annotate(root, run, "--executor", "ray", "--jobs", "2")
    assert killer.killed is not None, "no Ray worker was seen running a unit"
    assert done.returncode == 0, done.stderr[-3000:]
    _assert_same(run, reference)
    assert "started a local Ray instance: CPU 2" in done.stderr


@pytest.fixture(scope="module")
def ray_head() -> Iterator[str]:
    """A Ray head node with 2 CPUs that several runs join (--ray-address): one start-up for all of them. Its
    raylet (and so its workers) inherits this checkout's code and one BLAS/OpenMP thread."""
    from ray.cluster_utils import Cluster

    with pytest.MonkeyPatch.context() as env:  # only while the head starts: later runs set their own
        for key, value in THREADS.items():
            env.setenv(key, value)
        env.setenv("RAY_ENABLE_UV_RUN_RUNTIME_ENV", "0")
        env.setenv("PYTHONPATH", os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
        cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 2, "include_dashboard": False})
    try:
        yield cluster.address
    finally:
        cluster.shutdown()


@needs_ray
def test_ray_driver_killed_mid_run_then_rerun_skips_finished_units(root: Path, reference, ray_head: str,  # noqa: ANN001
                                                                  tmp_path: Path) -> None:
    run = tmp_path / "run"
    ray = ("--executor", "ray", "--ray-address", ray_head)
    # after-work@5: four units recorded (ingest 2, then the first two estimator units to come back: the
    # stages are chained per sequence, so which ones depends on the workers), the fifth returned but not recorded.
    killed = _annotate(root, run, *ray, env={"SYNCPOSE_FAULT": "after-work@5"})
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-3000:]
    done = sorted(r["unit"] for r in map(json.loads, (p.read_text() for p in (run / "state").rglob("*.json")))
                  if r["status"] == "done")
    assert len(done) == 4 and {"ingest/easy_a", "ingest/easy_b"} <= set(done), done
    resumed = _annotate(root, run, *ray)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    for unit in done:
        assert f"Skipping {unit}: nothing changed" in resumed.stderr
    _assert_same(run, reference)
