"""Evaluate stage: ATE (SE(3), Sim(3)), RPE, rotation error, the trivial reference and success by ETH3D's
SLAM rules, their summary, and a picture per sequence (``plot_sequence``, matplotlib imported lazily)."""

from .alignment import Similarity, umeyama_alignment
from .evaluate import (
    AlignedEstimate,
    EvaluateConfig,
    align_estimate,
    compare_with_ground_truth,
    evaluate_trajectory,
    evaluate_tum_file,
    trajectory_from_poses,
)
from .metrics import rotation_errors, trivial_ate
from .summary import EvaluationSummary, MethodTotals, SequenceResult, summarize_evaluations

__all__ = [
    "AlignedEstimate",
    "EvaluateConfig",
    "align_estimate",
    "compare_with_ground_truth",
    "plot_sequence",
    "rotation_errors",
    "trivial_ate",
    "EvaluationSummary",
    "MethodTotals",
    "SequenceResult",
    "Similarity",
    "evaluate_trajectory",
    "evaluate_tum_file",
    "summarize_evaluations",
    "trajectory_from_poses",
    "umeyama_alignment",
]


def plot_sequence(path, aligned, **kwargs):
    """Write the PNG of one evaluated sequence: :func:`stages.evaluate.plots.plot_sequence`, behind a
    wrapper so that importing the evaluate stage never imports matplotlib."""
    from .plots import plot_sequence as _plot

    return _plot(path, aligned, **kwargs)
