"""Scoring a baseline result against the sequence's ground truth."""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from stages.baselines import BaselineResult
from stages.common import Trajectory
from stages.evaluate import evaluate_trajectory


def score(frames: pa.Table, result: BaselineResult) -> dict:
    """The evaluation row of ``result`` (posed frames only)."""
    ts = np.asarray(frames.column("timestamp").to_numpy())
    posed = result.posed
    estimate = Trajectory(ts[posed], result.world_from_cam[posed]) if posed.any() else None
    return evaluate_trajectory(frames.column("sequence")[0].as_py(), frames, estimate, method="test", pass_=0,
                               source="memory")
