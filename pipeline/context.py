"""What every pipeline step needs: the run's configuration, its layout and the sequences to work on."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow.compute as pc

from manifests import ManifestError, read_manifest, read_metadata

from .config import RunConfig
from .layout import RunLayout

log = logging.getLogger("syncpose.pipeline")


@dataclass
class RunContext:
    config: RunConfig
    download_errors: dict[str, str] = field(default_factory=dict)  # sequence -> why its download failed

    @property
    def layout(self) -> RunLayout:
        return self.config.layout

    def selected(self, name: str) -> bool:
        return not self.config.sequences or name in self.config.sequences

    def ingested_sequences(self, with_ground_truth: bool = False) -> list[str]:
        """Sequences whose ingest succeeded (status ok and a frames manifest), in name order; optionally
        only those with a ground-truth file."""
        path = self.layout.sequences
        if not path.exists():
            return []
        table = read_manifest(path, "sequences")
        ok = table.filter(pc.equal(table["status"], "ok"))
        if with_ground_truth:
            ok = ok.filter(ok["has_ground_truth"])
        names = sorted(n for n in ok["name"].to_pylist() if self.selected(n))
        return [n for n in names if self.layout.frames(n).exists()]


    def failed_sequences(self) -> dict[str, str]:
        """Selected sequences whose ingest failed -> the recorded error."""
        path = self.layout.sequences
        if not path.exists():
            return {}
        rows = read_manifest(path, "sequences").to_pylist()
        return {r["name"]: r["error"] or "ingest failed" for r in rows if r["status"] != "ok" and self.selected(r["name"])}


def manifest_fingerprint(path: Path) -> str:
    """The fingerprint a stage stored in a manifest's metadata (raises ManifestError if it has none)."""
    meta = read_metadata(path)
    if "fingerprint" not in meta:
        raise ManifestError(path, "no fingerprint in the metadata: not written by a syncpose stage")
    return meta["fingerprint"]
