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
