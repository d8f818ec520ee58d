"""ORB-SLAM3 in RGB-D mode through the optional ``pyorbslam3`` bindings (GPL-3.0).

Never imported by the core: this module imports ``pyorbslam3`` inside :func:`estimate_orbslam3` only, and
the benchmark runs it in a worker process. Install with ``pip install syncpose[orbslam3]``.

The bindings ship no vocabulary. ``OrbSlam3Config.vocabulary`` takes the official ``ORBvoc.txt``; without
it a vocabulary is built from the ORB descriptors of the sequence's own frames (``orb_vocabulary``) and
cached. Every result's info says which one was used.

Tracking is reported, not hidden: ``tracking_losses`` (OK -> lost), ``reinitializations`` (a new map after
a loss) and ``maps``. Poses: ORB-SLAM3's own trajectory file (every tracked frame relative to its
optimised reference keyframe, after loop closing and bundle adjustment). With several maps only the one
that tracked the most frames is used (frames of other maps are unposed, as ETH3D's rules count them):
its poses come from the trajectory file when it is the last (active) map and from the online tracking
poses otherwise, since the file expresses every frame in the active map's world.
"""

from __future__ import annotations

import importlib.util
import logging
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa

from stages.common import read_tum_trajectory

from .frames import SequenceFrames, nan_poses
from .orb_vocabulary import cached_vocabulary
from .types import BaselineConfig, BaselineError, BaselineResult, MethodUnavailable

log = logging.getLogger("syncpose.baselines")

INSTALL_HINT = "pip install syncpose[orbslam3]"
TIMESTAMP_TOLERANCE_S = 5e-4  # the trajectory file prints timestamps with 6 decimals


def nearest_within(sorted_ts: np.ndarray, query_ts: np.ndarray, tolerance_s: float) -> np.ndarray:
    """For each of ``query_ts`` [M], the index of the nearest of ``sorted_ts`` [N] within the tolerance, or -1."""
    if len(sorted_ts) == 0:
        return np.full(len(query_ts), -1)
    hi = np.searchsorted(sorted_ts, query_ts).clip(0, len(sorted_ts) - 1)
    lo = (hi - 1).clip(0, len(sorted_ts) - 1)
    pick = np.where(np.abs(sorted_ts[hi] - query_ts) <= np.abs(sorted_ts[lo] - query_ts), hi, lo)
    return np.where(np.abs(sorted_ts[pick] - query_ts) <= tolerance_s, pick, -1)


def available() -> bool:
    """Whether the bindings are installed (looked up, not imported)."""
    return importlib.util.find_spec("pyorbslam3") is not None


def settings_yaml(seq: SequenceFrames, config: BaselineConfig) -> str:
    """ORB-SLAM3 settings (its original, unversioned OpenCV-YAML layout) for the sequence's RGB-D camera.

    Intrinsics in OpenCV's pixel convention, which is the frames' (ETH3D's). Depth is passed in metres,
    so ``DepthMapFactor`` is 1. The viewer keys are required by ORB-SLAM3 even without a viewer.
    """
    c = config.orbslam3

    def real(x: float) -> str:
        return f"{float(x):.10f}"  # OpenCV's YAML reads "40" as an integer, and ORB-SLAM3 then rejects it

    k1, k2, p1, p2, k3 = seq.distortion or (0.0, 0.0, 0.0, 0.0, 0.0)
    fps = 1.0 / np.median(np.diff(seq.timestamps)) if len(seq) > 1 else 30.0
    lines = [
        "%YAML:1.0",
        'Camera.type: "PinHole"',
        f"Camera.fx: {real(seq.fx)}", f"Camera.fy: {real(seq.fy)}",
        f"Camera.cx: {real(seq.cx)}", f"Camera.cy: {real(seq.cy)}",
        f"Camera.k1: {real(k1)}", f"Camera.k2: {real(k2)}", f"Camera.p1: {real(p1)}", f"Camera.p2: {real(p2)}",
        *([f"Camera.k3: {real(k3)}"] if k3 else []),
        f"Camera.width: {seq.width}", f"Camera.height: {seq.height}",
        f"Camera.fps: {real(max(1.0, float(fps)))}",
        f"Camera.bf: {real(c.baseline_bf)}",
        "Camera.RGB: 1",
        f"ThDepth: {real(c.close_depth_factor)}",
        "DepthMapFactor: 1.0",
        f"ORBextractor.nFeatures: {int(c.num_features)}",
        f"ORBextractor.scaleFactor: {real(c.scale_factor)}",
        f"ORBextractor.nLevels: {c.num_levels}",
        f"ORBextractor.iniThFAST: {c.ini_fast}",
        f"ORBextractor.minThFAST: {c.min_fast}",
        "Viewer.KeyFrameSize: 0.05", "Viewer.KeyFrameLineWidth: 1.0", "Viewer.GraphLineWidth: 0.9",
        "Viewer.PointSize: 2.0", "Viewer.CameraSize: 0.08", "Viewer.CameraLineWidth: 3.0",
        "Viewer.ViewpointX: 0.0", "Viewer.ViewpointY: -0.7", "Viewer.ViewpointZ: -1.8", "Viewer.ViewpointF: 500.0",
    ]
    return "\n".join(lines) + "\n"


def resolve_vocabulary(seq: SequenceFrames, config: BaselineConfig) -> tuple[Path, str]:
    """(vocabulary file, description for the result's info)."""
    c = config.orbslam3
    if c.vocabulary:
        path = Path(c.vocabulary).expanduser()
        if not path.is_file():
            raise BaselineError(f"vocabulary {path} does not exist")
        return path, f"user: {path}"
    cache = Path(c.cache_dir).expanduser() if c.cache_dir else Path.home() / ".cache" / "syncpose" / "orbvoc"
    path = cached_vocabulary(seq.rgb_paths, cache, k=c.vocabulary_k, depth=c.vocabulary_depth, seed=config.seed,
                             max_images=c.vocabulary_images)
    return path, f"self-built from {min(len(seq), c.vocabulary_images)} frames of {seq.sequence}: {path}"


def estimate_orbslam3(frames: pa.Table, config: BaselineConfig) -> BaselineResult:
    """ORB-SLAM3 RGB-D on one sequence (see the module docstring)."""
    if not available():
        raise MethodUnavailable(f"pyorbslam3 is not installed; install with {INSTALL_HINT}")
    import pyorbslam3  # GPL-3.0: imported only here, inside the worker

    start = time.perf_counter()
    seq = SequenceFrames.from_table(frames)
    vocabulary, vocabulary_info = resolve_vocabulary(seq, config)
    n = len(seq)
    online = nan_poses(n)
    map_of = np.full(n, -1)
    ok_states = {pyorbslam3.TrackingState.OK, pyorbslam3.TrackingState.OK_KLT}
    lost_states = {pyorbslam3.TrackingState.LOST, pyorbslam3.TrackingState.RECENTLY_LOST}
    fresh_states = {pyorbslam3.TrackingState.NOT_INITIALIZED, pyorbslam3.TrackingState.NO_IMAGES_YET}
    losses = reinits = 0
    current_map = -1  # -1: never initialised
    was_ok = needs_new_map = False
    with tempfile.TemporaryDirectory(prefix="syncpose-orbslam3-") as tmp:
        settings = Path(tmp) / "settings.yaml"
        settings.write_text(settings_yaml(seq, config), encoding="utf-8")
        slam = pyorbslam3.Slam(str(vocabulary), str(settings), pyorbslam3.Sensor.RGBD)
        try:
            for i in range(n):
                result = slam.track_rgbd(seq.read_rgb(i), seq.read_depth_m(i), float(seq.timestamps[i]))
                ok = result.state in ok_states and result.pose_valid
                if ok and (current_map < 0 or needs_new_map):
                    reinits += int(current_map >= 0)  # a new map after a loss (ORB-SLAM3 reset or new Atlas map)
                    current_map += 1
                    needs_new_map = False
                if was_ok and result.state in lost_states:
                    losses += 1
                if current_map >= 0 and result.state in fresh_states:
                    needs_new_map = True  # relocalising keeps the map; initialising again starts a new one
                if ok:
                    online[i] = np.asarray(result.pose_wc, dtype=np.float64)  # world_from_cam (ORB-SLAM's Twc)
                    map_of[i] = current_map
                was_ok = ok
        finally:
            slam.shutdown()
        trajectory_file = Path(tmp) / "trajectory.txt"
        if current_map >= 0:
            slam.save_trajectory_tum(str(trajectory_file))
        written = trajectory_file.is_file() and trajectory_file.stat().st_size > 0
        repeated = drop_repeated_stamps(trajectory_file) if written else 0
        saved = read_tum_trajectory(trajectory_file) if written else None

    info = {"frames": n, "tracking_losses": losses, "reinitializations": reinits, "maps": current_map + 1,
            "vocabulary": vocabulary_info, "repeated_trajectory_lines": repeated}
    if current_map < 0:
        raise BaselineError(f"never initialised on {n} frames (too few ORB features with valid depth?)")
    counts = np.bincount(map_of[map_of >= 0], minlength=current_map + 1)
    best = int(np.argmax(counts))
    poses = nan_poses(n)
    use_file = best == current_map and saved is not None
    if use_file:
        mine = np.flatnonzero(map_of == best)
        match = nearest_within(saved.timestamps, seq.timestamps[mine], TIMESTAMP_TOLERANCE_S)
        poses[mine[match >= 0]] = saved.world_from_cam[match[match >= 0]]
    else:
        poses[map_of == best] = online[map_of == best]
    posed = np.isfinite(poses).all(axis=(1, 2))
    if posed.any():
        first = poses[np.flatnonzero(posed)[0]]
        poses[posed] = np.linalg.inv(first) @ poses[posed]  # the map's world at its first posed frame
    info.update({"registered": int(posed.sum()), "map_used": best,
                 "frames_in_other_maps": int(np.sum((map_of >= 0) & (map_of != best))),
                 "poses_from": "trajectory file" if use_file else "online tracking"})
    runtime = time.perf_counter() - start
    log.info("orbslam3 %s: %d/%d frames posed, %d tracking losses, %d maps, vocabulary %s, %.1f s", seq.sequence,
             info["registered"], n, losses, info["maps"], vocabulary_info, runtime)
    return BaselineResult(poses, info, runtime)


def drop_repeated_stamps(path: Path) -> int:
    """ORB-SLAM3's trajectory file can list a frame twice (the same timestamp on consecutive lines, seen after
    a relocalisation); keep the last line of each run of equal timestamps. Returns how many were dropped."""
    lines = [line for line in path.read_text(encoding="utf-8").splitlines() if line.strip() and not line.startswith("#")]
    kept: list[str] = []
    for line in lines:
        if kept and kept[-1].split()[0] == line.split()[0]:
            kept[-1] = line
        else:
            kept.append(line)
    if len(kept) != len(lines):
        path.write_text("\n".join(kept) + "\n", encoding="utf-8")
    return len(lines) - len(kept)
