"""The start-up check of every node of a Ray cluster: same syncpose, same shared folders, before any unit runs.

A unit that runs on a node with another syncpose (another version, or other code at the same version) could
write outputs the driver's fingerprints do not describe; a node that does not see the dataset or the run
directory at the driver's paths fails every unit it gets, or worse, writes into a folder nobody reads. So
the Ray executor runs :func:`node_facts` once on each node (a zero-CPU task pinned to the node) and compares
what comes back with the driver's own facts (:func:`differences`): any difference is an error naming the
node and what differs, raised before the first unit is handed over.
"""

from __future__ import annotations

import hashlib
import socket
import sys
from dataclasses import dataclass, field
from pathlib import Path

PACKAGES = ("manifests", "syncmatch", "stages", "pipeline")


@dataclass(frozen=True)
class PathView:
    """What one process sees at a path: whether it is a folder, how many entries it holds, and for the
    run directory the content of its lock file (the driver's pid: the same folder, not a look-alike)."""

    path: str
    is_dir: bool
    entries: int = 0
    lock: str | None = None
    error: str | None = None


@dataclass(frozen=True)
class NodeFacts:
    """What a node runs and sees."""

    node: str  # Ray node id
    host: str
    version: str
    source: str  # digest of the syncpose sources the node imports
    python: str
    paths: tuple[PathView, ...] = field(default_factory=tuple)


def package_version() -> str:
    """The installed syncpose version (read now, not at import: what this process's sys.path resolves)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("syncpose")
    except PackageNotFoundError:
        return "0.0.0+source"


def source_digest() -> str:
    """sha256 (16 hex digits) over the relative paths and bytes of every .py file of the syncpose packages
    this process imports: equal versions with different code (an editable install at another commit) differ."""
    import importlib.util

    digest = hashlib.sha256()
    for name in PACKAGES:
        spec = importlib.util.find_spec(name)  # where the import would come from, without importing it
        if spec is None or not spec.submodule_search_locations:
            digest.update(f"{name}: missing\0".encode())
            continue
        base = Path(list(spec.submodule_search_locations)[0]).resolve()
        for path in sorted(base.rglob("*.py")):
            digest.update(f"{name}/{path.relative_to(base).as_posix()}\0".encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


def view(path: str) -> PathView:
    """What this process sees at ``path``."""
    p = Path(path)
    try:
        if not p.is_dir():
            return PathView(path, False)
        lock = p / ".lock"
        return PathView(path, True, sum(1 for _ in p.iterdir()),
                        lock.read_text(encoding="utf-8").strip() if lock.is_file() else None)
    except OSError as exc:
        return PathView(path, False, error=f"{type(exc).__name__}: {exc}")


def node_facts(paths: list[str]) -> NodeFacts:
    """The facts of the node this runs on (the probe task's body)."""
    from .worker import node_id

    return NodeFacts(node_id(), socket.gethostname(), package_version(), source_digest(),
                     ".".join(map(str, sys.version_info[:2])), tuple(view(p) for p in paths))


def differences(expected: NodeFacts, got: NodeFacts, roles: dict[str, str]) -> list[str]:
    """What differs between the driver's facts and a node's, one readable line each (empty: the node is fine).
    ``roles`` names each path (``dataset root``, ``run directory``)."""
    out = []
    if got.version != expected.version:
        out.append(f"syncpose {got.version} is installed there, the driver runs {expected.version}")
    elif got.source != expected.source:
        out.append(f"its syncpose sources differ from the driver's (digest {got.source}, driver {expected.source}; "
                   f"same version {got.version}: install the same commit on every node)")
    if got.python != expected.python:
        out.append(f"Python {got.python} there, {expected.python} on the driver")
    for mine, theirs in zip(expected.paths, got.paths):
        role = roles.get(mine.path, "path")
        if mine.is_dir and not theirs.is_dir:
            why = f" ({theirs.error})" if theirs.error else ""
            out.append(f"the {role} {mine.path} does not exist there{why}: it must be on a filesystem every node "
                       "mounts at the same path")
        elif mine.is_dir and theirs.entries != mine.entries:
            out.append(f"the {role} {mine.path} holds {theirs.entries} entries there, {mine.entries} on the driver "
                       "(another folder at the same path: not the shared filesystem?)")
        elif mine.lock is not None and theirs.lock != mine.lock:
            out.append(f"the {role} {mine.path} there is not the driver's (its lock file says "
                       f"{theirs.lock!r}, the driver's says {mine.lock!r}): not the shared filesystem?")
    return out


def describe(facts: NodeFacts) -> str:
    return f"node {facts.node} ({facts.host})"


__all__ = ["NodeFacts", "PathView", "describe", "differences", "node_facts", "package_version", "source_digest",
           "view"]
