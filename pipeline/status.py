"""``syncpose status``: a stage x sequence table of done / stale / failed (with reason) / pending."""

from __future__ import annotations

import logging
from pathlib import Path

from rich.table import Table

from manifests import ManifestError, read_manifest
from stages.common import InputError

from .context import RunContext
from .runner import Stage, Unit, unit_state
from .state import FAILED, StateStore, UnitRecord
from .steps import BaselineStep, EvaluateStep, ExportStep, IngestStep
from .steps.estimate_steps import ESTIMATOR_STAGES, estimator_steps
from .steps.sources import PoseSource

log = logging.getLogger("syncpose.pipeline")

STYLE = {"done": "green", "stale": "yellow", "failed": "red", "pending": "dim"}


def _step_for(ctx: RunContext, record: UnitRecord) -> Stage:
    params = record.params
    if record.stage == "export":
        return ExportStep(ctx, params["format"], PoseSource(params["source"]), Path(params["out"]),
                          voxel=(params.get("mesh") or {}).get("voxel_size"))
    if record.stage == "report":
        from .steps.report_step import ReportStep

        return ReportStep(ctx, PoseSource(params["label"]), Path(params["out"]))
    if record.stage == "evaluate":
        if params.get("source"):
            return EvaluateStep(ctx, source=PoseSource(params["source"]), label=params["label"])
        return EvaluateStep(ctx, trajectories={k: Path(v) if v else None for k, v in params["trajectories"].items()},
                            label=params["label"], whole_dataset=params.get("whole_dataset"))
    if record.stage == BaselineStep.name:
        from stages.baselines import BaselineConfig

        return BaselineStep(ctx, params["method"], BaselineConfig.from_dict(params["config"]))
    if record.stage == "finetune":
        from .steps.finetune_step import finetune_step

        return finetune_step(ctx, int(params.get("pass", 0)))
    if record.stage in ESTIMATOR_STAGES:
        pass_ = int(params.get("pass", 0))
        if pass_ > 0:
            from .steps.finetune_step import pass_context

            ctx = pass_context(ctx, pass_)
        step = next(s for s in estimator_steps(ctx, pass_) if s.name == record.stage)
        step.label = params.get("label", step.label)
        return step
    return IngestStep(ctx)


def column_of(record: UnitRecord) -> str:
    """Column title for a record: its stage, and its qualifier (e.g. "export gt-tum")."""
    parts = record.unit.split("/")
    return " ".join(parts[:-1])


def unit_states(ctx: RunContext) -> dict[str, dict[str, tuple[str, str | None]]]:
    """column -> sequence -> (state, failure reason)."""
    store = StateStore(ctx.layout)
    records = store.all()
    planned: dict[str, Unit] = {}
    steps: dict[str, Stage] = {"ingest": IngestStep(ctx)}
    for record in records:
        steps.setdefault(column_of(record), _step_for(ctx, record))
    for column, step in steps.items():
        try:
            for unit in step.plan():
                planned[unit.id] = unit
        except (InputError, ManifestError, OSError, KeyError, ValueError) as exc:
            log.warning("status: cannot re-plan %s (%s); showing recorded states", column, exc)
    table: dict[str, dict[str, tuple[str, str | None]]] = {}
    for record in records:
        unit = planned.get(record.unit)
        if record.status == FAILED:
            state = "failed"
        elif unit is None:
            state = "stale"  # its inputs are gone or no longer planned
        else:
            state = unit_state(store, unit)
        table.setdefault(column_of(record), {})[record.sequence] = (state, record.error)
    for unit_id, unit in planned.items():
        column = " ".join(unit_id.split("/")[:-1])
        table.setdefault(column, {}).setdefault(unit.sequence, ("pending", None))
    # Downstream units read the manifests ingest wrote; while a sequence's ingest is not done, what they
    # produced from it is out of date too.
    for sequence, (state, _) in table.get("ingest", {}).items():
        if state == "done":
            continue
        for column, cells in table.items():
            if column != "ingest" and cells.get(sequence, ("", None))[0] == "done":
                cells[sequence] = ("stale", f"ingest is {state}")
    return table


def status_table(ctx: RunContext) -> Table:
    """The rich table printed by ``syncpose status``."""
    states = unit_states(ctx)
    if ctx.layout.sequences.exists():
        # The dataset as last ingested plus what ingest would pick up now (new sequences show as pending);
        # records of sequences that are gone are history.
        sequences = set(read_manifest(ctx.layout.sequences, "sequences")["name"].to_pylist())
        sequences |= set(states.get("ingest", {}))
    else:
        sequences = {seq for col in states.values() for seq in col}
    order = ["ingest", *ESTIMATOR_STAGES, "finetune", "export", "evaluate", "report"]
    columns = sorted(states, key=lambda c: (order.index(c.split()[0]) if c.split()[0] in order else 9, c))
    table = Table(title=f"syncpose status: {ctx.layout.root} ({ctx.config.dataset})")
    table.add_column("sequence")
    for column in columns:
        table.add_column(column)
    has_quality = _quality_labels(ctx)
    for label in has_quality:
        table.add_column(f"quality {label}")
    for seq in sorted(sequences):
        cells = []
        for column in columns:
            state, error = states.get(column, {}).get(seq, ("-", None))
            text = state if error is None else f"{state}: {error}"
            cells.append(f"[{STYLE.get(state, '')}]{_escape(text)}[/]" if state in STYLE else text)
        table.add_row(_escape(seq), *cells, *_quality_cell(ctx, seq, has_quality))
    return table


def _quality_labels(ctx: RunContext) -> list[str]:
    folder = ctx.layout.manifests / "quality"
    return sorted(p.name for p in folder.iterdir() if p.is_dir()) if folder.exists() else []


def _quality_cell(ctx: RunContext, sequence: str, labels: list[str]) -> list[str]:
    """The estimator's own verdict per label: "ok" or "likely failed: why"."""
    cells = []
    for label in labels:
        path = ctx.layout.quality(label, sequence)
        if not path.exists():
            cells.append("-")
            continue
        try:
            row = read_manifest(path, "quality").to_pylist()[0]
        except ManifestError as exc:
            cells.append(_escape(f"unreadable: {exc.problem}"))
            continue
        cells.append(_escape(f"likely failed: {row['reason']}") if row["likely_failed"] else "[green]ok[/]")
    return cells


def _escape(text: str) -> str:
    return text.replace("[", "\\[")
