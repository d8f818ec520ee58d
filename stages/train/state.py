"""The resumable training state: model, optimizer, scheduler, RNG, step and history in one atomic file.

Written with ``manifests.atomic_open`` (temporary file, fsync, rename), so a kill leaves the previous state
or the new one, never half of one. Read back with ``weights_only`` loading; every refusal names the file.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from manifests import atomic_open

STATE_FORMAT = "syncpose.train.state"
STATE_VERSION = 1


class TrainStateError(ValueError):
    """A training state file that cannot be resumed from (message: ``<path>: <problem>``)."""


def save_state(path: Path, payload: dict[str, Any]) -> Path:
    """Write ``payload`` (plain types and tensors) atomically, tagged with the format and its version."""
    with atomic_open(path, "wb") as handle:
        torch.save({"format": STATE_FORMAT, "version": STATE_VERSION, **payload}, handle)
    return Path(path)


def load_state(path: Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """The payload of a training state file; raises TrainStateError naming the file."""
    path = Path(path)
    if path.is_dir():
        raise TrainStateError(f"{path}: is a folder, not a training state file")
    if not path.is_file():
        raise TrainStateError(f"{path}: training state file does not exist")
    if os.path.getsize(path) == 0:
        raise TrainStateError(f"{path}: training state file is empty")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch raises several types for unreadable files
        raise TrainStateError(f"{path}: not a readable training state (truncated or corrupt?): {exc}") from exc
    if not isinstance(payload, dict) or payload.get("format") != STATE_FORMAT:
        tag = payload.get("format") if isinstance(payload, dict) else None
        raise TrainStateError(f"{path}: not a syncpose training state (format {tag!r}, expected {STATE_FORMAT!r})")
    version = payload.get("version")
    if not isinstance(version, int) or version > STATE_VERSION:
        raise TrainStateError(f"{path}: training state version {version!r} is newer than this syncpose supports "
                              f"({STATE_VERSION}); upgrade syncpose or start over with --no-resume")
    if version < STATE_VERSION:
        raise TrainStateError(f"{path}: training state version {version} is older than {STATE_VERSION}; "
                              "start over with --no-resume")
    missing = [k for k in ("step", "model", "optimizer", "scheduler", "rng", "history", "run_fingerprint")
               if k not in payload]
    if missing:
        raise TrainStateError(f"{path}: training state lacks {missing}")
    return payload
