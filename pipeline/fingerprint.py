"""Fingerprints: what a unit of work depends on, hashed.

A unit's fingerprint chains the fingerprints of its input manifests (stored in their metadata), the
stage's configuration, the manifest schema version and the package version. Only data goes in: configs
are turned into canonical JSON, never Python callables or object reprs.
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from manifests import SCHEMA_VERSION

from . import __version__


def to_plain(obj: Any) -> Any:
    """Dataclasses, enums, paths, tuples and mappings -> JSON-ready plain data (sorted, canonical)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, enum.Enum):
        return to_plain(obj.value)
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, Mapping):
        return {str(k): to_plain(v) for k, v in sorted(obj.items(), key=lambda kv: str(kv[0]))}
    if isinstance(obj, (list, tuple)):
        return [to_plain(v) for v in obj]
    if isinstance(obj, (str, int, float, bool)) or obj is None:
        return obj
    raise TypeError(f"cannot fingerprint a {type(obj).__name__}: only plain data and dataclasses of it")


def fingerprint(stage: str, config: Any, inputs: Sequence[str] | Mapping[str, str]) -> str:
    """Hash of (stage, config, input fingerprints, schema version, package version); 16 hex digits."""
    payload = {
        "stage": stage,
        "config": to_plain(config),
        "inputs": to_plain(inputs),
        "schema_version": SCHEMA_VERSION,
        "package_version": __version__,
    }
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def files_fingerprint(paths: Sequence[Path]) -> str:
    """Cheap fingerprint of raw input files: names, sizes and modification times (absent files too)."""
    parts = []
    for path in sorted(paths):
        try:
            st = os.stat(path)
            parts.append(f"{path}:{st.st_size}:{st.st_mtime_ns}")
        except FileNotFoundError:
            parts.append(f"{path}:absent")
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:16]
