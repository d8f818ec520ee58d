"""Configuration and result types shared by the baselines.

Every baseline is a function ``estimate(frames: pa.Table, config: BaselineConfig) -> BaselineResult``:
``frames`` is the FRAMES manifest of one sequence, the result holds one ``world_from_cam`` per frame (NaN
where the method posed none) in metres and OpenCV camera axes, so every method writes the same poses
manifest and is scored by the same evaluation.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from stages.common import InputError


class BaselineError(RuntimeError):
    """A baseline ran but produced nothing usable (no model, no frame posed); the message says why."""


class BaselineFailure(InputError):
    """A baseline that failed on a sequence (crash, time-out, error, nothing posed), as a per-sequence
    failure the pipeline records without a traceback: ``path`` is the run's log, ``problem`` the reason."""


class MethodUnavailable(RuntimeError):
    """The method's optional dependency is not installed; the message says how to install it."""


@dataclass
class ColmapConfig:
    """pycolmap SfM (``colmap`` incremental, ``glomap`` global mapper).

    exhaustive_max_frames: sequences up to this many frames are matched exhaustively, longer ones
        sequentially (each frame with the next ``sequential_overlap``; ``quadratic_overlap`` adds
        frames 2^k apart, COLMAP's default for video).
    max_num_features: SIFT features per image. min_scale_observations: fewest SfM observations with
    valid sensor depth needed to recover the metric scale (else the run fails: an unscaled
    trajectory's SE(3) ATE would mean nothing).
    """

    exhaustive_max_frames: int = 40
    sequential_overlap: int = 10
    quadratic_overlap: bool = True
    max_num_features: int = 8192
    min_num_matches: int = 15
    min_scale_observations: int = 20
    max_depth_m: float = 20.0


@dataclass
class Open3DConfig:
    """Open3D RGB-D odometry + pose graph (in the style of Open3D's reconstruction system).

    depth_max_m: depth beyond this is ignored. max_depth_diff_m: odometry correspondence threshold
    (Open3D's default 0.07; its reconstruction system uses 0.07 too). keyframe_interval: every k-th frame
    is a keyframe; loop closures are tried between keyframes up to ``loop_window`` keyframes apart and
    between any keyframes whose current estimates are within ``loop_radius_m`` and ``loop_angle_deg``
    (revisits). preference_loop_closure: weight of loop edges in ``global_optimization`` (Open3D's
    reconstruction system uses 0.1 for RGB-D odometry loops). edge_prune_threshold: loop edges with a
    larger line-process weight drop are pruned (Open3D's default 0.25).
    """

    depth_max_m: float = 4.0
    max_depth_diff_m: float = 0.07
    keyframe_interval: int = 5
    loop_window: int = 4
    loop_radius_m: float = 0.5
    loop_angle_deg: float = 45.0
    max_loops_per_keyframe: int = 3
    min_loop_fitness: float = 0.3
    preference_loop_closure: float = 0.1
    edge_prune_threshold: float = 0.25
    feature_init: bool = True  # ORB + depth RANSAC initial guess where the odometry prior fails


@dataclass
class OrbSlam3Config:
    """ORB-SLAM3 in RGB-D mode (optional extra ``pyorbslam3``, GPL-3.0).

    vocabulary: path of the official ``ORBvoc.txt`` (DBoW2 text format); None builds one from the
    sequence's own ORB descriptors (``vocabulary_k`` branches, ``vocabulary_depth`` levels) and caches it
    in ``cache_dir`` (default ``~/.cache/syncpose/orbvoc``). Which one was used is in every result's info.
    """

    vocabulary: str | None = None
    cache_dir: str | None = None
    vocabulary_k: int = 10
    vocabulary_depth: int = 5
    vocabulary_images: int = 200
    num_features: int = 1000
    scale_factor: float = 1.2
    num_levels: int = 8
    ini_fast: int = 20
    min_fast: int = 7
    close_depth_factor: float = 40.0  # ORB-SLAM3's ThDepth: close points are within factor * baseline
    baseline_bf: float = 40.0  # Camera.bf (fx * virtual baseline), only used for the close/far split


@dataclass
class BaselineConfig:
    """Settings of every baseline. ``time_limit_s``: per-sequence limit of an isolated run (then killed);
    ``num_threads``: threads a method may use (-1: all)."""

    seed: int = 0
    time_limit_s: float = 3600.0
    num_threads: int = -1
    colmap: ColmapConfig = field(default_factory=ColmapConfig)
    open3d: Open3DConfig = field(default_factory=Open3DConfig)
    orbslam3: OrbSlam3Config = field(default_factory=OrbSlam3Config)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> BaselineConfig:
        """Rebuild from :meth:`to_dict` output (unknown keys are errors, missing ones take defaults)."""
        return _from_dict(cls, data)


def _from_dict(cls: type, data: dict[str, Any]) -> Any:
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown settings {sorted(unknown)}")
    kwargs = {}
    for key, value in data.items():
        hint = hints[key]
        kwargs[key] = _from_dict(hint, value) if dataclasses.is_dataclass(hint) and isinstance(value, dict) else value
    return cls(**kwargs)


@dataclass
class BaselineResult:
    """What a baseline returns for one sequence.

    world_from_cam: [N x 4 x 4] float64, one per frame in frame-index order; rows of NaN where the method
        posed no pose (unregistered, lost, or outside the largest model).
    info: plain-data counts and settings worth reporting: ``registered`` frames, ``models``,
        ``tracking_losses``, ``vocabulary``, the scale recovered from depth, ...
    runtime_s: wall-clock seconds of the estimate itself (reading images included).
    """

    world_from_cam: np.ndarray
    info: dict[str, Any] = field(default_factory=dict)
    runtime_s: float = 0.0

    def __post_init__(self) -> None:
        self.world_from_cam = np.asarray(self.world_from_cam, dtype=np.float64)
        if self.world_from_cam.ndim != 3 or self.world_from_cam.shape[1:] != (4, 4):
            raise ValueError(f"world_from_cam must be [N x 4 x 4], got {self.world_from_cam.shape}")

    @property
    def posed(self) -> np.ndarray:
        """[N] bool: frames with a finite pose."""
        return np.isfinite(self.world_from_cam).all(axis=(1, 2))

    @property
    def num_posed(self) -> int:
        return int(self.posed.sum())
