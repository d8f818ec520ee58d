"""Pipeline steps: each adapts one stage library (stages/) to units of work on a run directory."""

from .evaluate_step import EvaluateStep
from .export_step import ExportStep
from .ingest_step import IngestStep

__all__ = ["EvaluateStep", "ExportStep", "IngestStep"]
