"""Ingest as units: one per sequence folder, fingerprinted by its list files and settings."""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path

from manifests import read_manifest, to_table, write_manifest
from stages.common import InputError
from stages.ingest import SequenceRef, discover_sequences, download_eth3d, failed_sequence_row, ingest_sequence

from ..context import RunContext
from ..fingerprint import files_fingerprint, fingerprint, to_plain
from ..runner import Stage, StageReport, Unit, UnitResult

log = logging.getLogger("syncpose.pipeline")

# Files whose size and modification time stand for a sequence's content in its fingerprint.
SEQUENCE_FILES = ("rgb.txt", "depth.txt", "associated.txt", "calibration.txt", "groundtruth.txt", "rgb", "depth")


class IngestStep(Stage):
    name = "ingest"

    def __init__(self, ctx: RunContext) -> None:
        self.ctx = ctx
        self.params = {}

    @property
    def root(self) -> Path:
        return Path(self.ctx.config.root)

    def effective_config(self) -> dict:
        conf = self.ctx.config
        return {"dataset": conf.dataset, "root": conf.root, "sequences": conf.sequences, "ingest": conf.ingest,
                **({"download": conf.download} if conf.preset.download else {})}

    def prepare(self) -> None:
        preset = self.ctx.config.preset
        if preset.synthesize:
            from stages.synth import write_demo  # imported here: rendering pulls in open3d

            log.info("Rendering the synthetic demo dataset into %s (skips what is already there)", self.root)
            write_demo(self.root, seed=self.ctx.config.seed)
        if preset.download:
            results = download_eth3d(self.root, self.ctx.config.sequences, self.ctx.config.download)
            self.ctx.download_errors = {r.name: r.error or "download failed" for r in results if not r.ok}

    def plan(self) -> list[Unit]:
        refs = discover_sequences(self.ctx.config.preset.reader_kind, self.root, self.ctx.config.sequences)
        known = {ref.name for ref in refs}
        units = [self._unit(ref) for ref in refs]
        # A sequence whose download failed has no folder to discover: it still gets a (failing) unit.
        for name, error in sorted(self.ctx.download_errors.items()):
            if name not in known:
                units.append(self._unit(SequenceRef(name=name, path=self.root / name, split="unknown"), error))
        return units

    def _unit(self, ref: SequenceRef, download_error: str | None = None) -> Unit:
        conf = self.ctx.config
        settings = {"dataset": conf.preset.reader_kind, "path": str(ref.path.resolve()), "split": ref.split,
                    "ingest": to_plain(conf.ingest), "download_error": download_error}
        fp = fingerprint("ingest", settings, {"files": files_fingerprint([ref.path / f for f in SEQUENCE_FILES])})
        layout = self.ctx.layout

        def work() -> UnitResult:
            if download_error is not None:
                raise InputError(ref.path, f"download failed: {download_error}")
            result = ingest_sequence(ref, conf.preset.reader_kind, conf.ingest)
            frames_path = write_manifest("frames", result.frames, layout.frames(ref.name), {"fingerprint": fp})
            row_path = write_manifest("sequences", [result.sequence], layout.sequence_row(ref.name), {"fingerprint": fp})
            return UnitResult([frames_path, row_path], f"{result.frames.num_rows} frames")

        def on_failure(error: str) -> None:
            layout.frames(ref.name).unlink(missing_ok=True)  # never leave frames of an older, good version
            row = failed_sequence_row(ref, conf.preset.reader_kind, error)
            write_manifest("sequences", [row], layout.sequence_row(ref.name), {"fingerprint": fp})

        return Unit(self.name, ref.name, fp, work, on_failure=on_failure)

    def finish(self, report: StageReport) -> None:
        """Gather every per-sequence row into ``manifests/sequences.parquet`` (sorted by name)."""
        folder = self.ctx.layout.sequence_row("x").parent
        rows = []
        for path in sorted(folder.glob("*.parquet")) if folder.exists() else []:
            rows.extend(read_manifest(path, "sequences").to_pylist())
        rows.sort(key=lambda r: r["name"])
        digest = hashlib.sha256(repr(rows).encode()).hexdigest()[:16]
        write_manifest("sequences", to_table("sequences", rows), self.ctx.layout.sequences, {"fingerprint": digest})
        ok = sum(r["status"] == "ok" for r in rows)
        log.info("sequences.parquet: %d sequences, %d ok, %d failed", len(rows), ok, len(rows) - ok)
