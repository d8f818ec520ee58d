"""Completion records: one small JSON file per unit of work, written atomically and last.

A unit is done only when its record says ``done`` with the fingerprint it was run under and every
output it lists still exists. A record is never written before the outputs it names are durable, so a
kill at any point leaves either a complete unit or one that reruns.
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from manifests import atomic_write_json

from .layout import RunLayout

log = logging.getLogger("syncpose.pipeline")

DONE = "done"
FAILED = "failed"


@dataclass
class UnitRecord:
    unit: str  # e.g. "ingest/seq_a", "export/gt-tum/seq_a"
    stage: str
    sequence: str
    status: str  # DONE or FAILED
    fingerprint: str
    outputs: list[str] = field(default_factory=list)  # relative to the run directory where inside it
    params: dict[str, Any] = field(default_factory=dict)  # what rebuilds the stage (format, source, ...)
    error: str | None = None
    summary: str | None = None
    finished_at: str = ""
    seconds: float = 0.0
    # Where the unit ran (records written before these fields read them as None / 1): the node (the Ray
    # node id on a Ray cluster, else the host name), the worker process (host:pid) and how many times it
    # was started (more than 1: its worker or node was lost and it ran again elsewhere).
    node: str | None = None
    worker: str | None = None
    attempts: int = 1


class StateStore:
    """Reads and writes the completion records of one run directory."""

    def __init__(self, layout: RunLayout) -> None:
        self.layout = layout

    def path(self, unit_id: str) -> Path:
        return self.layout.state / f"{unit_id}.json"

    def read(self, unit_id: str) -> UnitRecord | None:
        path = self.path(unit_id)
        if not path.exists():
            return None
        try:
            return UnitRecord(**json.loads(path.read_text(encoding="utf-8")))
        except (OSError, ValueError, TypeError) as exc:
            log.warning("%s: unreadable completion record (%s); the unit will run again", path, exc)
            return None

    def write(self, record: UnitRecord) -> None:
        atomic_write_json(self.path(record.unit), asdict(record))

    def all(self) -> list[UnitRecord]:
        if not self.layout.state.exists():
            return []
        records = []
        for path in sorted(self.layout.state.rglob("*.json")):
            unit_id = path.relative_to(self.layout.state).with_suffix("").as_posix()
            record = self.read(unit_id)
            if record is not None:
                records.append(record)
        return records

    def outputs_exist(self, record: UnitRecord) -> bool:
        """Every output is there: a file, or a folder with something in it (an emptied store is gone)."""
        return all(_present(self.resolve(p)) for p in record.outputs)

    def resolve(self, output: str) -> Path:
        path = Path(output)
        return path if path.is_absolute() else self.layout.root / path

    def relative(self, output: Path) -> str:
        try:
            return output.resolve().relative_to(self.layout.root.resolve()).as_posix()
        except ValueError:
            return str(output.resolve())


def _present(path: Path) -> bool:
    if path.is_dir():
        return any(path.iterdir())
    return path.exists()
