"""The sync stage: robust synchronization of the accepted pairs, pose-based loop closures, GART
re-matching and a second synchronization; every frame gets a pose (interpolated where unregistered).

Importing the package imports no torch or syncmatch: everything but :class:`SyncStageConfig` is loaded
from :mod:`.sync` on first use.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from stages.common.lazy import lazy_exports

from .config import SyncStageConfig

if TYPE_CHECKING:
    from .sync import Graph, SyncOutcome, fill_unregistered, pose_loop_candidates, solve, synchronize_sequence

__all__ = ["Graph", "SyncOutcome", "SyncStageConfig", "fill_unregistered", "pose_loop_candidates", "solve",
           "synchronize_sequence"]

__getattr__, __dir__ = lazy_exports(
    __name__, {name: ".sync" for name in __all__ if name != "SyncStageConfig"}, globals())
