"""The sync stage: robust synchronization of the accepted pairs, pose-based loop closures, GART
re-matching and a second synchronization; every frame gets a pose (interpolated where unregistered)."""

from .sync import Graph, SyncOutcome, SyncStageConfig, fill_unregistered, pose_loop_candidates, solve, synchronize_sequence

__all__ = ["Graph", "SyncOutcome", "SyncStageConfig", "fill_unregistered", "pose_loop_candidates", "solve",
           "synchronize_sequence"]
