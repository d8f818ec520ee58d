"""The match stage: candidate pairs (time window, all pairs for short sequences, retrieval loop
candidates), each registered by ratio-test matching and WP-RANSAC on depth-lifted keypoints."""

from .candidates import CandidateConfig, all_pairs, candidate_pairs, retrieval_pairs, window_pairs
from .match import MatchStageConfig, match_sequence

__all__ = ["CandidateConfig", "MatchStageConfig", "all_pairs", "candidate_pairs", "match_sequence",
           "retrieval_pairs", "window_pairs"]
