"""Report stage: one self-contained HTML page per run (summary, sortable sequence table, per-sequence
sections with ground-truth-free pictures, and the evaluation pictures where ground truth exists)."""

from .page import PageData, render_page
from .report import ReportConfig, SequenceInputs, sequence_part
from .signals import FrameSignals, frame_signals

__all__ = ["FrameSignals", "PageData", "ReportConfig", "SequenceInputs", "frame_signals", "render_page",
           "sequence_part"]
