"""TUM trajectories ready for an ETH3D SLAM submission: ``<seq>.txt`` and ``<seq>_runtime.txt``."""

from __future__ import annotations

import logging
import math
from pathlib import Path

from manifests import atomic_write_text
from stages.common import Trajectory, format_tum_trajectory

from .inputs import PosedFrames
from .paths import sequence_dir

logger = logging.getLogger("syncpose.export")


def write_tum(posed: PosedFrames, out_dir: Path, runtime_s: float | None = None) -> list[Path]:
    """Write ``out_dir/<seq>.txt`` (``timestamp tx ty tz qx qy qz qw``, world_from_cam, scalar last).

    With ``runtime_s`` also ``out_dir/<seq>_runtime.txt``: one number, the run time in seconds, as the
    ETH3D submission format asks. Returns the files written.
    """
    if runtime_s is not None and not (math.isfinite(runtime_s) and runtime_s >= 0):
        raise ValueError(f"runtime_s must be a finite number of seconds >= 0, got {runtime_s!r}")
    sequence_dir(out_dir, posed.sequence)  # validates the name
    path = Path(out_dir) / f"{posed.sequence}.txt"
    written = [atomic_write_text(path, format_tum_trajectory(Trajectory(posed.timestamp, posed.world_from_cam)))]
    if runtime_s is not None:
        written.append(atomic_write_text(Path(out_dir) / f"{posed.sequence}_runtime.txt", f"{runtime_s:.6f}\n"))
    logger.info("%s: wrote TUM trajectory with %d poses to %s", posed.sequence, len(posed), path)
    return written
