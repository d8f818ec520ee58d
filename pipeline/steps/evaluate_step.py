"""Evaluate as units: one per (sequence, estimate); the reports gather every sequence of a label."""

from __future__ import annotations

import logging
from pathlib import Path

from manifests import atomic_write_text, read_manifest, to_table, write_manifest
from stages.common import read_tum_trajectory
from stages.evaluate import evaluate_trajectory, summarize_evaluations, trajectory_from_poses

from ..context import RunContext, manifest_fingerprint
from ..output import print_result
from ..fingerprint import files_fingerprint, fingerprint, to_plain
from ..runner import Stage, StageReport, Unit, UnitResult
from .sources import PoseSource

log = logging.getLogger("syncpose.pipeline")


class EvaluateStep(Stage):
    """Scores estimates against the ingested ground truth by ETH3D's rules.

    The estimate is a pose source of the run (``source``) or, for other tools' outputs, TUM files
    (``trajectories``: sequence -> file) evaluated under ``label``.
    """

    name = "evaluate"

    def __init__(
        self,
        ctx: RunContext,
        source: PoseSource | None = None,
        trajectories: dict[str, Path] | None = None,
        label: str | None = None,
    ) -> None:
        if (source is None) == (trajectories is None):
            raise ValueError("evaluate needs exactly one of a pose source or trajectory files")
        self.ctx = ctx
        self.source = source
        self.trajectories = {k: Path(v).resolve() for k, v in (trajectories or {}).items()}
        self.label = label or (source.label if source else "external")
        self.params = {"label": self.label, "source": source.label if source else None,
                       "trajectories": {k: str(v) for k, v in sorted(self.trajectories.items())}}
        self.summary = None

    def plan(self) -> list[Unit]:
        units = []
        for sequence in self.ctx.ingested_sequences():
            if self.source is not None and not self.source.available(self.ctx, sequence):
                continue
            if self.source is None and sequence not in self.trajectories:
                continue
            units.append(self._unit(sequence))
        if self.source is None:
            for name in sorted(set(self.trajectories) - {u.sequence for u in units}):
                log.warning("%s: trajectory %s names no ingested sequence of this run; not evaluated",
                            name, self.trajectories[name])
        return units

    def _unit(self, sequence: str) -> Unit:
        layout = self.ctx.layout
        conf = self.ctx.config.evaluate
        if self.source is not None:
            estimate_fp = self.source.fingerprint(self.ctx, sequence)
        else:
            estimate_fp = files_fingerprint([self.trajectories[sequence]])
        inputs = {"frames": manifest_fingerprint(layout.frames(sequence)), "estimate": estimate_fp}
        fp = fingerprint(self.name, {"params": self.params, "conf": to_plain(conf)}, inputs)
        out = layout.evaluation(self.label, sequence)

        def work() -> UnitResult:
            frames = read_manifest(layout.frames(sequence), "frames")
            if self.source is not None:
                estimate = trajectory_from_poses(self.source.load(self.ctx, sequence, frames))
                method, pass_, origin = self.source.method, self.source.pass_, str(self.source.path(self.ctx, sequence))
            else:
                estimate = read_tum_trajectory(self.trajectories[sequence])
                method, pass_, origin = self.label, None, str(self.trajectories[sequence])
            row = evaluate_trajectory(sequence, frames, estimate, method=method, pass_=pass_, source=origin, conf=conf)
            write_manifest("evaluations", [row], out, {"fingerprint": fp})
            ate = row.get("ate_se3_cm")
            verdict = "success" if row["success"] else "fail"
            text = f"ATE {ate:.2f} cm, {verdict}" if ate is not None else f"not evaluated: {row.get('error')}"
            return UnitResult([out], text)

        return Unit(self.name, sequence, fp, work, qualifier=self.label, params=self.params)

    def finish(self, report: StageReport) -> None:
        """Gather the label's per-sequence rows into reports/<label>.parquet and .md, and print them."""
        folder = self.ctx.layout.evaluation(self.label, "x").parent
        paths = sorted(folder.glob("*.parquet")) if folder.exists() else []
        rows = [r for p in paths for r in read_manifest(p, "evaluations").to_pylist() if self.ctx.selected(r["sequence"])]
        if not rows:
            log.warning("evaluate %s: nothing was evaluated", self.label)
            return
        table = to_table("evaluations", rows)
        write_manifest("evaluations", table, self.ctx.layout.report(self.label, ".parquet"))
        self.summary = summarize_evaluations(table)
        atomic_write_text(self.ctx.layout.report(self.label, ".md"), self.summary.markdown())
        print_result(self.summary.rich_table())
        log.info("report: %s", self.ctx.layout.report(self.label, ".md"))
