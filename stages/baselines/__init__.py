"""Baselines in the same harness: other tools' pose estimators writing the same poses manifest.

Each is ``estimate(frames: pa.Table, config: BaselineConfig) -> BaselineResult`` (one ``world_from_cam``
per frame, NaN where unposed): ``colmap`` and ``glomap`` (pycolmap SfM with the frames' fixed intrinsics,
scaled by depth), ``open3d`` (RGB-D odometry and a loop-closing pose graph) and ``orbslam3`` (optional
GPL extra ``pyorbslam3``). :func:`run_isolated` runs one in its own process so native crashes and hangs
become recorded failures. Importing this package imports none of the methods' dependencies.
"""

from .isolation import FAILED, OK, SKIPPED, IsolatedRun, read_result, run_isolated, write_result
from .registry import METHODS, MethodSpec, method_version, resolve_estimator, unavailable_reason
from .types import (
    BaselineConfig,
    BaselineError,
    BaselineFailure,
    BaselineResult,
    ColmapConfig,
    MethodUnavailable,
    Open3DConfig,
    OrbSlam3Config,
)


def estimate(method: str, frames, config: BaselineConfig | None = None) -> BaselineResult:
    """Run a baseline in this process (no isolation: a native crash takes the caller down)."""
    return resolve_estimator(method)(frames, config or BaselineConfig())


__all__ = [
    "FAILED",
    "METHODS",
    "OK",
    "SKIPPED",
    "BaselineConfig",
    "BaselineError",
    "BaselineFailure",
    "BaselineResult",
    "ColmapConfig",
    "IsolatedRun",
    "MethodSpec",
    "MethodUnavailable",
    "Open3DConfig",
    "OrbSlam3Config",
    "estimate",
    "method_version",
    "read_result",
    "resolve_estimator",
    "run_isolated",
    "unavailable_reason",
    "write_result",
]
