"""The CLI driver starts without the heavy libraries: the units import them where they run.

Each check runs in a fresh interpreter (this test process has imported torch long ago). A failure names the
chain of imports, from the first repository module, that brought the library in.
"""

from __future__ import annotations

import importlib
import json
import os
import subprocess
import sys

import pytest

from .helpers import REPO

HEAVY = ("torch", "syncmatch", "scipy", "open3d", "pycolmap", "matplotlib", "ray")

# Records, for the first import of each heavy top-level package, the repository frames on the stack.
_PROBE = """
import importlib, importlib.abc, json, sys, traceback
heavy = set(json.loads(sys.argv[1]))
repo = sys.argv[2]
chains = {}
class Spy(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        top = name.partition(".")[0]
        if top in heavy and top not in chains:
            chains[top] = [f"{f.filename[len(repo) + 1:]}:{f.lineno}: {f.line}" for f in traceback.extract_stack()
                           if f.filename.startswith(repo + "/")]
        return None
sys.meta_path.insert(0, Spy())
for module in sys.argv[3:]:
    importlib.import_module(module)
print(json.dumps({"chains": chains, "loaded": sorted(m for m in heavy if m in sys.modules)}))
"""


def _probe(*modules: str) -> dict:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    done = subprocess.run([sys.executable, "-c", _PROBE, json.dumps(HEAVY), str(REPO), *modules], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.splitlines()[-1])


def _explain(result: dict) -> str:
    return "\n".join(f"{name} imported by:\n  " + "\n  ".join(chain or ["(no repository frame)"])
                     for name, chain in result["chains"].items() if name in result["loaded"])


@pytest.mark.parametrize("module", ["pipeline.cli", "pipeline.config", "pipeline.status"])
def test_driver_imports_no_heavy_library(module: str) -> None:
    result = _probe(module)
    assert result["loaded"] == [], f"import {module} loaded {result['loaded']}:\n{_explain(result)}"


def test_forkserver_preload_still_imports_the_stage_code() -> None:
    """Pool workers fork from a server that imported the units' libraries once (not once per worker)."""
    from pipeline.executors.pool import PRELOAD

    result = _probe(*PRELOAD)
    assert {"torch", "syncmatch", "scipy", "pycolmap"} <= set(result["loaded"]), result["loaded"]


@pytest.mark.parametrize("package", ["stages.export", "stages.features", "stages.match", "stages.refine",
                                     "stages.sync", "stages.train"])
def test_lazy_packages_keep_their_public_names(package: str) -> None:
    module = importlib.import_module(package)
    for name in module.__all__:
        value = getattr(module, name)
        assert not isinstance(value, type(module)), f"{package}.{name} is a module, not the exported object"
        assert name in dir(module)
    with pytest.raises(AttributeError):
        getattr(module, "no_such_name")


def test_sync_config_bridge_steps_match_syncmatch() -> None:
    import syncmatch
    from stages.sync.config import BRIDGE_STEPS

    assert BRIDGE_STEPS == syncmatch.BRIDGE_STEPS


# A pool's workers, in a fresh interpreter (the forkserver is one per process: this test process's is started).
_POOL_PROBE = """
import json, sys
from pipeline.executors.pool import LIGHT_PRELOAD, PRELOAD, ProcessPool
pool = ProcessPool(2, preload=LIGHT_PRELOAD if sys.argv[1] == "light" else PRELOAD)
try:
    loaded = pool._get_pool().submit(eval, "sorted(m for m in ('torch', 'syncmatch', 'scipy') if m in __import__('sys').modules)")
    print(json.dumps(loaded.result(timeout=120)))
finally:
    pool.close()
"""


@pytest.mark.parametrize("kind", ["light", "full"])
def test_a_light_pools_workers_start_without_torch(kind: str) -> None:
    """ingest, export and evaluate run their units on a pool whose forkserver imports no torch, syncmatch or
    scipy (their units need none); the estimator commands' pools start with them."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    done = subprocess.run([sys.executable, "-c", _POOL_PROBE, kind], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=180)
    assert done.returncode == 0, done.stderr[-3000:]
    loaded = json.loads(done.stdout.splitlines()[-1])
    assert loaded == ([] if kind == "light" else ["scipy", "syncmatch", "torch"]), loaded


_THREADS_PROBE = """
import json, os, sys
from pipeline.executors.local import _restore_library_threads, _set_library_threads
saved = _set_library_threads(1)
before = "torch" in sys.modules
import torch  # what a unit does when it needs torch
inside = torch.get_num_threads()
_restore_library_threads(saved)
print(json.dumps([before, inside, os.environ.get("OMP_NUM_THREADS")]))
"""


def test_a_local_unit_loads_torch_only_if_it_uses_it_and_then_on_its_cores() -> None:
    """The sequential executor no longer imports torch to set its threads (an ingest unit never uses it);
    a unit that imports torch still gets the unit's core budget (--jobs 1: one thread), and the environment
    is left as it was."""
    env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}
    env["PYTHONPATH"] = str(REPO)
    done = subprocess.run([sys.executable, "-c", _THREADS_PROBE], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    assert json.loads(done.stdout.splitlines()[-1]) == [False, 1, None]
