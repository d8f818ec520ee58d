"""Ingest as units: one per sequence folder, fingerprinted by its list files and settings."""

from __future__ import annotations

import hashlib
import logging
import os
from pathlib import Path

from manifests import read_manifest, to_table, write_manifest
from stages.common import InputError
from stages.ingest import SequenceRef, discover_sequences, download_eth3d, failed_sequence_row, ingest_sequence
from stages.ingest.depth_calibration import with_depth_calibration

from ..context import RunContext
from ..fingerprint import files_fingerprint, fingerprint, to_plain
from ..runner import Stage, StageReport, Unit, UnitResult
from ..state import StateStore

log = logging.getLogger("syncpose.pipeline")

# Files whose sizes and modification times stand for a sequence's content in its fingerprint.
LIST_FILES = ("rgb.txt", "depth.txt", "associated.txt", "calibration.txt", "groundtruth.txt")
IMAGE_FOLDERS = ("rgb", "depth")


def sequence_files(folder: Path) -> list[Path]:
    """The list files and every image of a sequence folder (a directory scan: milliseconds per 1,000)."""
    paths = [folder / name for name in LIST_FILES]
    for sub in IMAGE_FOLDERS:
        if (folder / sub).is_dir():
            with os.scandir(folder / sub) as entries:
                paths.extend(Path(e.path) for e in entries if e.is_file())
    return paths


class IngestStep(Stage):
    name = "ingest"

    def __init__(self, ctx: RunContext, force: bool = False) -> None:
        self.ctx = ctx
        self.force = force  # also re-renders a demo dataset made with other settings
        self.params = {}
        self.planned_names: set[str] = set()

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
            from stages.synth import SynthOutputError, write_demo  # imported here: rendering pulls in open3d

            log.info("Rendering the synthetic demo dataset into %s (skips what is already there)", self.root)
            try:
                write_demo(self.root, seed=self.ctx.config.seed, overwrite=self.force)
            except SynthOutputError as exc:
                raise InputError(self.root, f"{exc}. The demo in {self.root} was rendered with other settings: "
                                 "pass --force to re-render it, or another --root for this --seed") from exc
        if preset.download:
            results = download_eth3d(self.root, self.ctx.config.sequences, self.ctx.config.download)
            self.ctx.download_errors = {r.name: r.error or "download failed" for r in results if not r.ok}

    def plan(self) -> list[Unit]:
        failed_downloads = self.ctx.download_errors
        names = self.ctx.config.sequences
        wanted = None if names is None else [n for n in names if n not in failed_downloads]
        refs = [] if wanted == [] else discover_sequences(self.ctx.config.preset.reader_kind, self.root, wanted)
        run_dir = self.ctx.layout.root.resolve()
        inside = [r for r in refs if run_dir == r.path.resolve() or r.path.resolve() in run_dir.parents]
        for ref in inside:
            log.info("Skipping %s: it holds this run directory (%s), not a sequence", ref.path, run_dir)
        refs = [r for r in refs if r not in inside]
        units = []
        for ref in refs:
            if ref.name in failed_downloads:
                continue
            try:
                units.append(self._unit(ref))
            except OSError as exc:  # e.g. an image folder that cannot be listed: this sequence fails alone
                units.append(self._unit(ref, planning_error=f"cannot read the sequence folder: {exc}"))
        # A sequence whose download failed may have no folder (or half of one): it gets a failing unit.
        for name, error in sorted(failed_downloads.items()):
            units.append(self._unit(SequenceRef(name=name, path=self.root / name, split="unknown"), error))
        self.planned_names = {u.sequence for u in units}
        return units

    def _unit(self, ref: SequenceRef, download_error: str | None = None, planning_error: str | None = None) -> Unit:
        conf = self.ctx.config
        settings = {"dataset": conf.preset.reader_kind, "path": str(ref.path.resolve()), "split": ref.split,
                    "ingest": to_plain(conf.ingest), "download_error": download_error}
        if planning_error is not None:  # only then: fingerprints of readable sequences stay as they were
            settings["planning_error"] = planning_error
        files = "unreadable" if planning_error else files_fingerprint(sequence_files(ref.path))
        fp = fingerprint("ingest", settings, {"files": files})
        layout = self.ctx.layout

        def work() -> UnitResult:
            if download_error is not None:
                raise InputError(ref.path, f"download failed: {download_error}")
            if planning_error is not None:
                raise InputError(ref.path, planning_error)
            result = ingest_sequence(ref, conf.preset.reader_kind, conf.ingest)
            frames, row = with_depth_calibration(result.frames, result.sequence, conf.ingest.depth_calibration)
            frames_path = write_manifest("frames", frames, layout.frames(ref.name), {"fingerprint": fp})
            row_path = write_manifest("sequences", [row], layout.sequence_row(ref.name), {"fingerprint": fp})
            return UnitResult([frames_path, row_path], f"{result.frames.num_rows} frames")

        def on_failure(error: str) -> None:
            layout.frames(ref.name).unlink(missing_ok=True)  # never leave frames of an older, good version
            row = failed_sequence_row(ref, conf.preset.reader_kind, error)
            write_manifest("sequences", [row], layout.sequence_row(ref.name), {"fingerprint": fp})

        return Unit(self.name, ref.name, fp, work, on_failure=on_failure)

    def finish(self, report: StageReport) -> None:
        """Gather every per-sequence row into ``manifests/sequences.parquet`` (sorted by name).

        Without a ``--sequences`` filter the dataset was discovered whole, so sequences of an earlier run
        that are no longer there (deleted, or another --root) are dropped with their frames.
        """
        layout = self.ctx.layout
        folder = layout.sequence_row("x").parent
        rows = []
        for path in sorted(folder.glob("*.parquet")) if folder.exists() else []:
            name = path.stem
            if self.ctx.config.sequences is None and name not in self.planned_names:
                log.warning("%s: no longer in %s; dropping it from the run's manifests", name, self.root)
                layout.frames(name).unlink(missing_ok=True)
                StateStore(layout).path(f"{self.name}/{name}").unlink(missing_ok=True)
                path.unlink()
                continue
            rows.extend(read_manifest(path, "sequences").to_pylist())
        rows.sort(key=lambda r: r["name"])
        digest = hashlib.sha256(repr(rows).encode()).hexdigest()[:16]
        write_manifest("sequences", to_table("sequences", rows), self.ctx.layout.sequences, {"fingerprint": digest})
        ok = sum(r["status"] == "ok" for r in rows)
        log.info("sequences.parquet: %d sequences, %d ok, %d failed", len(rows), ok, len(rows) - ok)
