"""The match stage: candidate pairs (time window, all pairs for short sequences, retrieval loop
candidates), each registered by ratio-test matching and WP-RANSAC on depth-lifted keypoints.

Importing the package imports no torch, scipy or syncmatch: :func:`match_sequence` is loaded on first use.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from stages.common.lazy import lazy_exports

from .candidates import CandidateConfig, all_pairs, candidate_pairs, retrieval_pairs, window_pairs
from .config import MatchStageConfig

if TYPE_CHECKING:
    from .match import match_sequence

__all__ = ["CandidateConfig", "MatchStageConfig", "all_pairs", "candidate_pairs", "match_sequence",
           "retrieval_pairs", "window_pairs"]

__getattr__, __dir__ = lazy_exports(__name__, {"match_sequence": ".match"}, globals())
