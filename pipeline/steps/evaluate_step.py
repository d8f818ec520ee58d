"""Evaluate as units: one per (sequence, estimate); the reports gather every sequence of a label."""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

from manifests import ManifestError, atomic_write_text, read_manifest, to_table, write_manifest
from stages.common import InputError, read_tum_trajectory
from stages.evaluate import (
    compare_with_ground_truth,
    evaluate_trajectory,
    plot_sequence,
    summarize_evaluations,
    trajectory_from_poses,
)

from ..context import RunContext, manifest_fingerprint
from ..output import print_result
from ..fingerprint import files_fingerprint, fingerprint, to_plain
from ..runner import Stage, StageReport, Unit, UnitResult, unplannable_unit
from .sources import PoseSource

log = logging.getLogger("syncpose.pipeline")


class EvaluateStep(Stage):
    """Scores estimates against the ingested ground truth by ETH3D's rules.

    The estimate is a pose source of the run (``source``) or, for other tools' outputs, TUM files
    (``trajectories``: sequence -> file, or None for a sequence the user has no file for). A sequence
    without an estimate is evaluated as a failure (ETH3D counts a missing trajectory as one), and a unit
    that breaks records an error row, so the report never shows an older result.
    """

    name = "evaluate"

    def __init__(
        self,
        ctx: RunContext,
        source: PoseSource | None = None,
        trajectories: dict[str, Path | None] | None = None,
        label: str | None = None,
        whole_dataset: bool | None = None,
    ) -> None:
        if (source is None) == (trajectories is None):
            raise ValueError("evaluate needs exactly one of a pose source or trajectory files")
        self.ctx = ctx
        self.source = source
        self.trajectories = {k: None if v is None else Path(v).resolve() for k, v in (trajectories or {}).items()}
        self.label = label or (source.label if source else "external")
        self.params = {"label": self.label, "source": source.label if source else None,
                       "trajectories": {k: None if v is None else str(v) for k, v in sorted(self.trajectories.items())}}
        # Scoring the whole dataset (a pose source, or a folder of trajectories) also counts the
        # sequences whose ingest failed, as failures; a single trajectory file scores one sequence.
        self.whole_dataset = source is not None if whole_dataset is None else whole_dataset
        self.params["whole_dataset"] = self.whole_dataset
        self.params["plots"] = True  # reports/<label>/<seq>.png beside the report
        self.summary = None
        self.planned_names: set[str] = set()

    def _estimate_path(self, sequence: str) -> Path | None:
        """Where the sequence's estimate is read from; None when it has none."""
        if self.source is not None:
            return self.source.path(self.ctx, sequence) if self.source.available(self.ctx, sequence) else None
        return self.trajectories[sequence]

    def plan(self) -> list[Unit]:
        units = []
        names = self.ctx.ingested_sequences()
        for sequence in names:
            if self.source is None and sequence not in self.trajectories:
                continue  # a single trajectory file was given for another sequence
            try:
                units.append(self._unit(sequence))
            except (ManifestError, InputError, OSError) as exc:
                units.append(unplannable_unit(self.name, sequence, exc, self.label, self.params))
        if self.whole_dataset:
            for sequence, error in sorted(self.ctx.failed_sequences().items()):
                units.append(self._failed_ingest_unit(sequence, error))
        if self.source is None:
            for name in sorted(set(self.trajectories) - set(names)):
                log.warning("%s: trajectory %s names no ingested sequence of this run; not evaluated",
                            name, self.trajectories[name])
        self.planned_names = {u.sequence for u in units}
        for unit in units:
            unit.on_failure = self._record_error(unit.sequence)
        return units

    def _unit(self, sequence: str) -> Unit:
        layout = self.ctx.layout
        conf = self.ctx.config.evaluate
        estimate_path = self._estimate_path(sequence)
        if estimate_path is None:
            estimate_fp = "missing"
        elif self.source is not None:
            estimate_fp = self.source.fingerprint(self.ctx, sequence)
        else:
            estimate_fp = files_fingerprint([estimate_path])
        inputs = {"frames": manifest_fingerprint(layout.frames(sequence)), "estimate": estimate_fp}
        fp = fingerprint(self.name, {"params": self.params, "conf": to_plain(conf)}, inputs)
        out = layout.evaluation(self.label, sequence)

        def work() -> UnitResult:
            frames = read_manifest(layout.frames(sequence), "frames")
            estimate, poses = None, None
            if estimate_path is not None and self.source is not None:
                poses = self.source.load(self.ctx, sequence, frames)
                estimate = trajectory_from_poses(poses)
            elif estimate_path is not None:
                estimate = read_tum_trajectory(estimate_path)
            method, pass_ = self._method()
            row = evaluate_trajectory(sequence, frames, estimate, method=method, pass_=pass_,
                                      source=str(estimate_path) if estimate_path else "", conf=conf)
            write_manifest("evaluations", [row], out, {"fingerprint": fp})
            outputs = [out]
            plot = self._plot(sequence, frames, estimate, poses, row)
            if plot is not None:
                outputs.append(plot)
            ate = row.get("ate_se3_cm")
            verdict = "success" if row["success"] else "fail"
            if row.get("trivial"):
                verdict += f" (trivial: reference {row['trivial_ate_cm']:.2f} cm)"
            text = f"ATE {ate:.2f} cm, {verdict}" if ate is not None else f"not evaluated: {row.get('error')}"
            return UnitResult(outputs, text)

        return Unit(self.name, sequence, fp, work, qualifier=self.label, params=self.params)

    def _plot(self, sequence: str, frames, estimate, poses, row: dict) -> Path | None:
        """Draw the sequence's picture; None (and no stale picture left) when it was not evaluated. A
        picture that cannot be drawn is logged and skipped: the evaluation itself is already written."""
        path = self.ctx.layout.plot(self.label, sequence)
        path.unlink(missing_ok=True)
        if row.get("ate_se3_cm") is None:
            return None
        try:
            aligned = compare_with_ground_truth(frames, estimate, self.ctx.config.evaluate)
            if aligned is None:
                return None
            kinds = None
            if poses is not None and "pose_kind" in poses.column_names:
                kinds = (poses.column("timestamp").to_pylist(), poses.column("pose_kind").to_pylist())
            verdict = "success" if row["success"] else "fail"
            title = (f"{sequence} -- {self.label}: ATE {row['ate_se3_cm']:.2f} cm (trivial reference "
                     f"{row['trivial_ate_cm']:.2f} cm{', TRIVIAL' if row['trivial'] else ''}), "
                     f"rotation {row['rot_err_mean_deg']:.2f} deg, {row['num_estimated']}/{row['num_frames']} "
                     f"frames estimated, {verdict}")
            return plot_sequence(path, aligned, title=title, pose_timestamps=kinds[0] if kinds else None,
                                 pose_kinds=kinds[1] if kinds else None,
                                 tolerance_s=self.ctx.config.evaluate.match_tolerance_s)
        except Exception:  # the evaluation row is written; a picture must not turn it into a failure
            log.exception("%s: could not draw %s", sequence, path)
            return None

    def _failed_ingest_unit(self, sequence: str, error: str) -> Unit:
        """A sequence that could not be ingested is scored as a failure (ETH3D counts it as one)."""
        fp = fingerprint(self.name, {"params": self.params, "ingest_error": error}, {})
        out = self.ctx.layout.evaluation(self.label, sequence)

        def work() -> UnitResult:
            method, pass_ = self._method()
            row = {"sequence": sequence, "method": method, "pass": pass_, "trajectory": None, "num_frames": 0,
                   "num_estimated": 0, "success": False, "error": f"ingest failed: {error}"}
            write_manifest("evaluations", [row], out, {"fingerprint": fp})
            self.ctx.layout.plot(self.label, sequence).unlink(missing_ok=True)
            return UnitResult([out], "not evaluated: its ingest failed")

        return Unit(self.name, sequence, fp, work, qualifier=self.label, params=self.params)

    def _method(self) -> tuple[str, int | None]:
        return (self.source.method, self.source.pass_) if self.source is not None else (self.label, None)

    def _record_error(self, sequence: str) -> Callable[[str], None]:
        """on_failure: replace the sequence's evaluation by an error row (a failure in the report)."""

        def record(error: str) -> None:
            method, pass_ = self._method()
            row = {"sequence": sequence, "method": method, "pass": pass_, "trajectory": None, "num_frames": 0,
                   "num_estimated": 0, "success": False, "error": error}
            write_manifest("evaluations", [row], self.ctx.layout.evaluation(self.label, sequence))
            self.ctx.layout.plot(self.label, sequence).unlink(missing_ok=True)  # never show an older picture

        return record

    def finish(self, report: StageReport) -> None:
        """Gather this run's per-sequence rows into reports/<label>.parquet and .md, and print them."""
        rows = []
        for sequence in sorted(self.planned_names):
            path = self.ctx.layout.evaluation(self.label, sequence)
            if path.exists():
                rows.extend(read_manifest(path, "evaluations").to_pylist())
        if not rows:
            log.warning("evaluate %s: nothing was evaluated", self.label)
            return
        table = to_table("evaluations", rows)
        write_manifest("evaluations", table, self.ctx.layout.report(self.label, ".parquet"))
        self.summary = summarize_evaluations(table)
        plots = {}
        for sequence in sorted(self.planned_names):
            plot = self.ctx.layout.plot(self.label, sequence)
            if plot.exists():
                plots[sequence] = plot.relative_to(plot.parent.parent).as_posix()  # relative to reports/
        atomic_write_text(self.ctx.layout.report(self.label, ".md"), self.summary.markdown(plots))
        print_result(self.summary.rich_table())
        log.info("report: %s", self.ctx.layout.report(self.label, ".md"))
