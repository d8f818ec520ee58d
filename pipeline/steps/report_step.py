"""The run report as units: one per sequence (its section, cached as JSON), gathered into one HTML page.

A sequence's part is redone only when one of its inputs changed (names, sizes and times of the
manifests and pictures it reads); gathering the page is cheap, so a rerun after a finished run costs
the reading of a few JSON files. The page goes to ``<run-dir>/report.html`` unless ``--out`` says else.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path

from manifests import ManifestError, atomic_write_json, atomic_write_text, read_manifest
from stages.common import InputError
from stages.evaluate import summarize_evaluations
from stages.export.mesh import mesh_paths
from stages.report import PageData, ReportConfig, SequenceInputs, render_page, sequence_part

from .. import __version__
from ..context import RunContext
from ..fingerprint import files_fingerprint, fingerprint, to_plain
from ..runner import Stage, StageReport, Unit, UnitResult, unplannable_unit
from .sources import PoseSource, pose_labels

log = logging.getLogger("syncpose.pipeline")


class ReportStep(Stage):
    name = "report"

    def __init__(self, ctx: RunContext, source: PoseSource, out: Path | None = None) -> None:
        if source.is_ground_truth:
            raise ValueError("the report shows an estimate: pass a poses label, not the ground truth")
        self.ctx = ctx
        self.source = source
        self.out = (out or ctx.layout.root / "report.html").resolve()
        self.conf = ReportConfig()
        self.params = {"label": source.label, "out": str(self.out), "conf": to_plain(self.conf)}
        self.planned: list[str] = []
        self.path: Path | None = None

    @property
    def _elsewhere(self) -> str | None:
        """A short hash of --out when the page is not the run's own: its parts and records are its own."""
        if self.out == (self.ctx.layout.root / "report.html").resolve():
            return None
        return hashlib.sha256(str(self.out).encode()).hexdigest()[:10]

    @property
    def qualifier(self) -> str:
        return self.source.label if self._elsewhere is None else f"{self.source.label}-{self._elsewhere}"

    def part_path(self, sequence: str) -> Path:
        """The cached part; a page written elsewhere (--out) keeps its own parts (its links differ)."""
        folder = "html" if self._elsewhere is None else f"html-{self._elsewhere}"
        return self.ctx.layout.root / "reports" / folder / self.source.label / f"{sequence}.json"

    def inputs(self, sequence: str) -> SequenceInputs:
        layout, label = self.ctx.layout, self.source.label
        pairs = layout.pairs(label, "sync", sequence)
        if not pairs.exists():
            pairs = layout.pairs(label, "match", sequence)
        mesh, preview = mesh_paths(layout.export_dir(label, "mesh"), sequence)
        return SequenceInputs(
            name=sequence, frames=layout.frames(sequence), poses=layout.poses(label, sequence),
            quality=layout.quality(label, sequence), pairs=pairs, evaluation=layout.evaluation(label, sequence),
            evaluation_plot=layout.plot(label, sequence), mesh_preview=preview, mesh=mesh,
            recording=layout.export_dir(label, "rerun") / f"{sequence}.rrd")

    def plan(self) -> list[Unit]:
        units = []
        names = self.ctx.ingested_sequences()
        missing = [n for n in names if not self.source.available(self.ctx, n)]
        if names and len(missing) == len(names):
            raise InputError(self.ctx.layout.poses_dir(self.source.label),
                             f"no {self.source.label} poses for any sequence: nothing to report")
        for sequence in names:
            try:
                units.append(self._unit(sequence))
            except (ManifestError, InputError, OSError) as exc:
                units.append(unplannable_unit(self.name, sequence, exc, self.qualifier, self.params))
        self.planned = [u.sequence for u in units]
        return units

    def _unit(self, sequence: str) -> Unit:
        inputs = self.inputs(sequence)
        candidates = [inputs.frames, inputs.poses, inputs.quality, inputs.pairs, inputs.evaluation,
                      inputs.evaluation_plot, inputs.mesh_preview, inputs.mesh, inputs.recording]
        fp = fingerprint(self.name, self.params, {"files": files_fingerprint([p for p in candidates if p])})
        out = self.part_path(sequence)

        def work() -> UnitResult:
            if not inputs.poses.exists():
                raise InputError(inputs.poses, f"no {self.source.label} poses for {sequence}")
            part = sequence_part(inputs, self.source.label, self.out.parent, self.conf)
            atomic_write_json(out, part)  # the unit's fingerprint is in its completion record (it names absolute paths)
            row = part["row"]
            return UnitResult([out], f"{row['verdict']}, {row['posed']} poses")

        return Unit(self.name, sequence, fp, work, qualifier=self.qualifier, params=self.params)

    def finish(self, report: StageReport) -> None:
        """Gather the parts of every planned sequence (and why the others have none) into the page."""
        rows, sections, failures = [], [], {}
        errors = {uid.rsplit("/", 1)[-1]: err for uid, err in report.failed.items()}
        for sequence in self.planned:
            path = self.part_path(sequence)
            if sequence in errors or not path.exists():
                failures[sequence] = errors.get(sequence, f"no report part ({path} missing)")
                continue
            part = json.loads(path.read_text(encoding="utf-8"))
            rows.append(part["row"])
            sections.append(part["html"])
        for sequence, error in self.ctx.failed_sequences().items():
            failures[sequence] = f"ingest failed: {error}"
        if not rows and not failures:
            log.warning("report: no sequence to report")
            return
        config = self.ctx.config
        data = PageData(
            title=f"syncpose report: {config.dataset} ({self.source.label})",
            subtitle=f"run {self.ctx.layout.root.resolve()} - data {config.root} - syncpose {__version__}",
            rows=rows, sections=sections, failures=failures, methods=self._methods(), links=self._links())
        self.path = atomic_write_text(self.out, render_page(data))
        log.info("report: %s (%d sequences, %.1f MB)", self.out, len(rows) + len(failures),
                 self.out.stat().st_size / 1e6)

    def _methods(self) -> list[dict]:
        """One row per evaluated poses label (reports/<label>.parquet), the ground truth's left out."""
        out = []
        for label in pose_labels(self.ctx):
            path = self.ctx.layout.report(label, ".parquet")
            if not path.exists():
                continue
            try:
                summary = summarize_evaluations(read_manifest(path, "evaluations"))
            except (ManifestError, ValueError) as exc:
                log.warning("report: %s", exc)
                continue
            for t in summary.totals:
                out.append({"label": label, "sequences": t.num_sequences, "evaluated": t.evaluated,
                            "successes": t.successes, "auc": t.auc})
        return out

    def _links(self) -> list[tuple[str, str]]:
        """Relative links to the Markdown evaluation reports beside the run."""
        links = []
        for label in pose_labels(self.ctx):
            md = self.ctx.layout.report(label, ".md")
            if md.exists():
                links.append((f"evaluation {label} (Markdown)", _relative(md, self.out.parent)))
        return links


def _relative(path: Path, base: Path) -> str:
    return Path(os.path.relpath(path.resolve(), base)).as_posix()
