"""Pipeline steps: each adapts one stage library (stages/) to units of work on a run directory."""

from .baseline_step import BaselineStep
from .evaluate_step import EvaluateStep
from .export_step import ExportStep
from .ingest_step import IngestStep

__all__ = ["BaselineStep", "EvaluateStep", "ExportStep", "IngestStep"]
