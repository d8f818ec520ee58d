"""`annotate --executor ray` on a real multi-node Ray cluster on this machine (``ray.cluster_utils.Cluster``: a
head and worker nodes, each its own raylet with one CPU, as Ray's own test suite does), the run directory on
the filesystem every node shares.

- units of one run land on more than one node (the completion records name the node), a worker node removed
  while it runs a unit makes that unit run again on another node, and the manifests, exports and reports
  equal those of a sequential run bit for bit, with every unit recorded exactly once;
- a worker node with another syncpose installed is refused at start-up, naming the node and the versions,
  before any unit runs anywhere.

No timing races: the test waits on observable state (completion records, the worker processes of a node's
raylet), each wait bounded; the worker running a unit on the node is frozen first (SIGSTOP), so its unit
cannot finish before the node is gone.
"""

from __future__ import annotations

import contextlib
import importlib.util
import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pyarrow as pa
import pytest

from stages.synth import family_config, write_sequence

from .helpers import REPO, manifest_tables
from .test_executors import THREADS, _annotate, _assert_same, _comparable, _exports

pytestmark = pytest.mark.skipif(importlib.util.find_spec("ray") is None,
                                reason="Ray is not installed (pip install 'syncpose[ray]'): the multi-node tests "
                                       "start a Ray cluster on this machine")

WAIT_S = 120.0  # bound of every wait on the cluster or the run


def _wait_for(what: str, check: Callable[[], Any], proc: subprocess.Popen | None = None,
              timeout: float = WAIT_S) -> Any:
    """Poll ``check`` until it returns something truthy; fail naming ``what`` on timeout or when ``proc``
    ended first (its stderr in the message)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = check()
        if value:
            return value
        if proc is not None and proc.poll() is not None:
            pytest.fail(f"the run ended before {what}:\n{proc.stderr.read()[-3000:] if proc.stderr else ''}")
        time.sleep(0.05)
    pytest.fail(f"timed out after {timeout:g} s waiting for {what}")


def _records(run: Path) -> list[dict]:
    out = []
    for path in (run / "state").rglob("*.json"):
        try:
            out.append(json.loads(path.read_text()))
        except (OSError, ValueError):  # being replaced right now: read it on the next poll
            continue
    return out


def _children_running_units(parent: int) -> list[int]:
    """Pids of the Ray workers of the raylet ``parent`` that are running a unit right now."""
    pids = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            if ppid == parent and Path(f"/proc/{entry}/cmdline").read_bytes().startswith(b"ray::execute_unit"):
                pids.append(int(entry))
        except (OSError, ValueError, IndexError):
            continue
    return pids


def _freeze_a_busy_worker(node: Any) -> int | None:
    """SIGSTOP a worker of ``node`` that runs a unit, so the unit cannot finish; its pid, or None when the
    worker was found idle once stopped (its title is its own: read after the stop, it cannot change)."""
    for pid in _children_running_units(_raylet_pid(node)):
        os.kill(pid, signal.SIGSTOP)
        try:
            if Path(f"/proc/{pid}/cmdline").read_bytes().startswith(b"ray::execute_unit"):
                return pid
        except OSError:
            pass
        os.kill(pid, signal.SIGCONT)
    return None


def _raylet_pid(node: Any) -> int:
    return node.all_processes["raylet"][0].process.pid


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("multinode") / "data"
    for k in range(3):
        write_sequence(root / f"easy_{k}", family_config("easy", num_frames=8, width=160, height=120), 40 + k)
    return root


@pytest.fixture(scope="module")
def reference(root: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, pa.Table], dict[str, bytes]]:
    run = tmp_path_factory.mktemp("multinode_ref") / "run"
    done = _annotate(root, run, "--jobs", "1")
    assert done.returncode == 0, done.stderr[-3000:]
    return _comparable(manifest_tables(run)), _exports(run)


def _cluster_environment(patch: pytest.MonkeyPatch) -> None:
    """Raylets (and so their workers) inherit this process's environment: this checkout's code, one thread."""
    patch.setenv("PYTHONPATH", os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
    for key, value in THREADS.items():
        patch.setenv(key, value)
    patch.setenv("RAY_ENABLE_UV_RUN_RUNTIME_ENV", "0")


@pytest.fixture
def cluster_env(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    _cluster_environment(monkeypatch)
    yield


def _start_cluster(workers: int, **worker_args: Any) -> Any:
    from ray.cluster_utils import Cluster

    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    nodes = [cluster.add_node(num_cpus=1, **worker_args) for _ in range(workers)]
    cluster.wait_for_nodes()
    return cluster, nodes


def _popen_annotate(root: Path, run: Path, address: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO), **THREADS)
    return subprocess.Popen([sys.executable, "-m", "pipeline.cli", "annotate", "--dataset", "folder", "--root", str(root),
                             "--run-dir", str(run), "--formats", "tum,colmap", "--no-finetune", "--executor", "ray",
                             "--ray-address", address], cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _check_lost_node_run(root: Path, reference: Any, run: Path, workers: int) -> None:
    """Start annotate on a head + ``workers`` worker nodes; once the first worker node has finished a unit
    and runs another, freeze that one and remove the node; the run must end as a sequential one."""
    cluster, nodes = _start_cluster(workers)
    victim = nodes[0]
    try:
        proc = _popen_annotate(root, run, cluster.address)
        try:
            _wait_for("a unit recorded as done on the first worker node",
                      lambda: any(r["node"] == victim.node_id and r["status"] == "done" for r in _records(run)), proc)
            frozen = _wait_for("a unit running on the first worker node", lambda: _freeze_a_busy_worker(victim), proc)
            try:
                cluster.remove_node(victim)
            finally:
                with contextlib.suppress(ProcessLookupError):  # stopped, it cannot see its raylet go: end it
                    os.kill(frozen, signal.SIGKILL)
            out, err = proc.communicate(timeout=300)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    finally:
        cluster.shutdown()
    assert proc.returncode == 0, err[-3000:]
    _assert_same(run, reference)
    records = _records(run)
    assert records and all(r["status"] == "done" for r in records)
    nodes_used = {r["node"] for r in records}
    assert victim.node_id in nodes_used and len(nodes_used) >= 2, nodes_used
    retried = [r for r in records if r["attempts"] >= 2]
    assert retried, "no unit ran again after its node was removed"
    assert all(r["node"] != victim.node_id for r in retried), retried
    assert f"node ID: {victim.node_id}" in err and "running it again (attempt 2 of 4)" in err
    # Each unit recorded exactly once: one "<unit>: <summary> (<s> s)" line of the driver per unit.
    log_text = "".join(p.read_text() for p in (run / "logs").glob("*.log"))
    for record in records:
        lines = re.findall(rf"syncpose\.pipeline: {re.escape(record['unit'])}: .*\(\d+\.\d s\)$", log_text, re.M)
        assert len(lines) == 1, (record["unit"], lines)
    assert "start-up check passed on" in err


def test_two_nodes_one_removed_mid_run_equals_sequential(root: Path, reference, cluster_env, tmp_path: Path) -> None:  # noqa: ANN001
    _check_lost_node_run(root, reference, tmp_path / "run", workers=1)


@pytest.mark.slow
def test_three_nodes_one_removed_mid_run_equals_sequential(root: Path, reference, cluster_env, tmp_path: Path) -> None:  # noqa: ANN001
    _check_lost_node_run(root, reference, tmp_path / "run", workers=2)


@pytest.fixture(scope="module")
def refusing_cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Any, list[Any]]]:
    """A head and one worker node whose Python finds syncpose 9.9.9 (a dist-info first on its path: what
    another install looks like to it), shared by the two start-up refusal tests (one cluster start, not two)."""
    fake = tmp_path_factory.mktemp("other_install")
    info = fake / "syncpose-9.9.9.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: syncpose\nVersion: 9.9.9\n")
    with pytest.MonkeyPatch.context() as patch:
        _cluster_environment(patch)
        path = os.pathsep.join([str(fake), os.environ["PYTHONPATH"]])
        cluster, nodes = _start_cluster(1, env_vars={"PYTHONPATH": path})
        try:
            yield cluster, nodes
        finally:
            cluster.shutdown()


def test_a_node_with_another_syncpose_version_is_refused_before_any_unit(root: Path, refusing_cluster,  # noqa: ANN001
                                                                         tmp_path: Path) -> None:
    """The worker node's other syncpose makes the run stop at start-up with the node and both versions
    named; no unit ran."""
    cluster, nodes = refusing_cluster
    run = tmp_path / "run"
    # The driver starts outside the checkout: Ray puts the driver's working directory first on its workers'
    # paths, and a checkout with `pip install -e` holds syncpose.egg-info, which would win over the fake.
    done = subprocess.run([sys.executable, "-m", "pipeline.cli", "annotate", "--dataset", "folder", "--root",
                           str(root), "--run-dir", str(run), "--formats", "tum,colmap", "--no-finetune",
                           "--executor", "ray", "--ray-address", cluster.address], cwd=tmp_path,
                          env=dict(os.environ, PYTHONPATH=str(REPO), **THREADS), capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 2, done.stderr[-3000:]
    assert f"node {nodes[0].node_id}" in done.stderr
    assert "syncpose 9.9.9 is installed there, the driver runs" in done.stderr
    assert f"node {cluster.head_node.node_id}" not in done.stderr  # the head has this checkout
    assert not _records(run), "a unit ran before the check"


def _private_mounts_work() -> bool:
    try:
        return subprocess.run(["unshare", "--mount", "true"], capture_output=True, timeout=30).returncode == 0
    except (OSError, subprocess.SubprocessError):
        return False


def test_nodes_without_the_dataset_path_are_refused_before_any_unit(root: Path, refusing_cluster,  # noqa: ANN001
                                                                   tmp_path: Path) -> None:
    """The driver sees the dataset on a mount of its own (a private mount namespace: a tmpfs only it sees,
    as when the dataset sits on a disk of the driver's machine and not on the shared filesystem); the nodes
    do not: the run stops at start-up naming every node and the path; no unit ran. (The worker node of this
    cluster also has another syncpose: every difference is listed, so the path is named for it too.)"""
    if not _private_mounts_work():
        pytest.skip("needs `unshare --mount` (root or CAP_SYS_ADMIN) to give the driver a mount the nodes lack")
    mount = tmp_path / "driver_only"
    mount.mkdir()
    private_root = mount / "data"
    run = tmp_path / "run"
    cluster, nodes = refusing_cluster
    node_ids = [cluster.head_node.node_id, *(n.node_id for n in nodes)]
    command = (f"mount -t tmpfs syncpose-test {mount} && cp -r {root} {private_root} && exec {sys.executable} -m "
               f"pipeline.cli annotate --dataset folder --root {private_root} --run-dir {run} --formats tum "
               f"--executor ray --ray-address {cluster.address}")
    done = subprocess.run(["unshare", "--mount", "--propagation", "private", "sh", "-c", command], cwd=REPO,
                          env=dict(os.environ, PYTHONPATH=str(REPO), **THREADS), capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 2, done.stderr[-3000:]
    for node_id in node_ids:
        assert f"node {node_id}" in done.stderr
    assert f"the dataset root {private_root} does not exist there" in done.stderr
    assert not _records(run), "a unit ran before the check"
    assert not any(mount.iterdir())  # the driver's tmpfs went with its namespace
