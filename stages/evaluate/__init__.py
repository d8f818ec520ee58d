"""Evaluate stage: ATE (SE(3), Sim(3)), RPE and success by ETH3D's SLAM rules, and their summary."""

from .alignment import Similarity, umeyama_alignment
from .evaluate import EvaluateConfig, evaluate_trajectory, evaluate_tum_file, trajectory_from_poses
from .summary import EvaluationSummary, MethodTotals, SequenceResult, summarize_evaluations

__all__ = [
    "EvaluateConfig",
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
