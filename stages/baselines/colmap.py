"""COLMAP (incremental) and GLOMAP (global) structure-from-motion through pycolmap, scaled by depth.

Front end (both): SIFT extraction with the sequence's fixed intrinsics -- one camera, PINHOLE ``fx fy cx
cy`` (OPENCV / FULL_OPENCV with the plumb-bob distortion where the frames record one), the principal point
shifted by +0.5 because COLMAP puts the centre of the top-left pixel at (0.5, 0.5) where the frames
(ETH3D) put it at (0, 0) -- then exhaustive matching for short sequences and sequential matching with
overlap for videos. Intrinsics are never refined.

Back end: ``incremental_mapping`` (colmap) or ``global_mapping`` (glomap). Of several disconnected
models the largest (most registered images) is used, as ETH3D's rules say: frames outside it have no
pose. SfM has no scale, so the metric scale is recovered from the depth maps: the median over every
triangulated observation of (sensor depth at the keypoint) / (depth of the 3D point in that camera).

Checked on the synthetic demo: where the SE(3) ATE is well above the Sim(3) one, the cause is the SfM
geometry, not the scale: a scale fitted so that the depth-lifted observations of each track meet in the
world (which uses the SfM rotations and camera centres, not its point depths) agreed with this median
within 5 %, while the rotations were ~1 deg off (rotation-translation ambiguity of low-parallax video).
"""

from __future__ import annotations

import logging
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from .frames import SequenceFrames, nan_poses
from .types import BaselineConfig, BaselineError, BaselineResult

log = logging.getLogger("syncpose.baselines")

COLMAP_PIXEL_OFFSET = 0.5  # COLMAP x = ETH3D x + 0.5 (centre of the top-left pixel at (0.5, 0.5))


def camera_model(seq: SequenceFrames) -> tuple[str, list[float]]:
    """COLMAP camera model name and parameters (COLMAP pixel convention) for the sequence's camera."""
    base = [seq.fx, seq.fy, seq.cx + COLMAP_PIXEL_OFFSET, seq.cy + COLMAP_PIXEL_OFFSET]
    if seq.distortion is None:
        return "PINHOLE", base
    k1, k2, p1, p2, k3 = seq.distortion
    if k3 == 0.0:
        return "OPENCV", base + [k1, k2, p1, p2]
    # FULL_OPENCV's radial term is (1 + k1 r2 + k2 r4 + k3 r6) / (1 + k4 r2 + k5 r4 + k6 r6): plumb-bob
    # with k4 = k5 = k6 = 0.
    return "FULL_OPENCV", base + [k1, k2, p1, p2, k3, 0.0, 0.0, 0.0]


def _front_end(seq: SequenceFrames, work: Path, conf: BaselineConfig) -> tuple[Path, Path, list[str], dict[str, Any]]:
    """Feature extraction and matching into ``work/database.db``; returns (database, image root, names, info)."""
    import pycolmap

    c = conf.colmap
    root, names = seq.image_root_and_names()
    database = work / "database.db"
    model, params = camera_model(seq)
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = model
    reader.camera_params = ",".join(f"{p:.10g}" for p in params)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = conf.num_threads
    extraction.use_gpu = False
    extraction.sift.max_num_features = c.max_num_features
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    pycolmap.extract_features(database, root, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu)
    timings["extract_s"] = time.perf_counter() - t0
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = conf.num_threads
    matching.use_gpu = False
    t0 = time.perf_counter()
    if len(names) <= c.exhaustive_max_frames:
        pairing = "exhaustive"
        pycolmap.match_exhaustive(database, matching_options=matching, device=pycolmap.Device.cpu)
    else:
        pairing = f"sequential (overlap {c.sequential_overlap}{', quadratic' if c.quadratic_overlap else ''})"
        options = pycolmap.SequentialPairingOptions()
        options.overlap = c.sequential_overlap
        options.quadratic_overlap = c.quadratic_overlap
        options.loop_detection = False  # needs a vocabulary tree file, which is not shipped
        options.num_threads = conf.num_threads
        pycolmap.match_sequential(database, matching_options=matching, pairing_options=options,
                                  device=pycolmap.Device.cpu)
    timings["match_s"] = time.perf_counter() - t0
    info = {"camera_model": model, "pairing": pairing, **{k: round(v, 3) for k, v in timings.items()}}
    return database, root, names, info


def _incremental(database: Path, root: Path, out: Path, conf: BaselineConfig) -> dict[int, Any]:
    import pycolmap

    options = pycolmap.IncrementalPipelineOptions()
    options.min_num_matches = conf.colmap.min_num_matches
    options.num_threads = conf.num_threads
    options.random_seed = conf.seed
    options.extract_colors = False
    options.ba_refine_focal_length = False
    options.ba_refine_principal_point = False
    options.ba_refine_extra_params = False
    options.mapper.abs_pose_refine_focal_length = False
    options.mapper.abs_pose_refine_extra_params = False
    options.mapper.random_seed = conf.seed
    options.triangulation.random_seed = conf.seed
    return pycolmap.incremental_mapping(database, root, out, options=options)


def _global(database: Path, root: Path, out: Path, conf: BaselineConfig) -> dict[int, Any]:
    import pycolmap

    options = pycolmap.GlobalPipelineOptions()
    options.min_num_matches = conf.colmap.min_num_matches
    options.num_threads = conf.num_threads
    options.random_seed = conf.seed
    options.mapper.random_seed = conf.seed
    options.mapper.num_threads = conf.num_threads
    ba = options.mapper.bundle_adjustment
    ba.refine_focal_length = False
    ba.refine_principal_point = False
    ba.refine_extra_params = False
    ba.ceres.use_gpu = False
    options.mapper.global_positioning.use_gpu = False
    options.mapper.rotation_averaging.random_seed = conf.seed
    options.mapper.global_positioning.random_seed = conf.seed
    return pycolmap.global_mapping(database, root, out, options=options)


def depth_scale_ratios(reconstruction: Any, seq: SequenceFrames, names: list[str], max_depth_m: float) -> np.ndarray:
    """Sensor depth / SfM depth of every triangulated observation with valid sensor depth, [M]."""
    position = {name: i for i, name in enumerate(names)}
    points = reconstruction.points3D
    ratios = []
    for image in reconstruction.images.values():
        if not image.has_pose or image.name not in position:
            continue
        obs = [(p.xy, p.point3D_id) for p in image.points2D if p.has_point3D()]
        if not obs:
            continue
        depth = seq.read_depth_m(position[image.name])  # registered to the (distorted) colour image
        xy = np.array([o[0] for o in obs], dtype=np.float64) - COLMAP_PIXEL_OFFSET  # -> ETH3D pixels
        X = np.array([points[o[1]].xyz for o in obs], dtype=np.float64)
        cam = np.asarray(image.cam_from_world().matrix(), dtype=np.float64)  # [3 x 4]
        z = X @ cam[2, :3] + cam[2, 3]  # depth of each point in this camera, SfM units
        u, v = np.rint(xy[:, 0]).astype(int), np.rint(xy[:, 1]).astype(int)
        inside = (u >= 0) & (v >= 0) & (u < depth.shape[1]) & (v < depth.shape[0]) & (z > 0)
        d = np.zeros(len(obs))
        d[inside] = depth[v[inside], u[inside]]
        ok = inside & (d > 0) & (d < max_depth_m)
        ratios.append(d[ok] / z[ok])
    return np.concatenate(ratios) if ratios else np.zeros(0)


def _poses_from_model(reconstruction: Any, names: list[str], scale: float) -> np.ndarray:
    """[N x 4 x 4] world_from_cam in metres (NaN for frames the model does not hold)."""
    position = {name: i for i, name in enumerate(names)}
    out = nan_poses(len(names))
    for image in reconstruction.images.values():
        if not image.has_pose or image.name not in position:
            continue
        cam_from_world = np.eye(4)
        cam_from_world[:3, :] = np.asarray(image.cam_from_world().matrix(), dtype=np.float64)
        world_from_cam = np.linalg.inv(cam_from_world)  # convention switch: COLMAP stores cam_from_world
        world_from_cam[:3, 3] *= scale  # the SfM world scaled to metres
        out[position[image.name]] = world_from_cam
    return out


def _run(frames: pa.Table, conf: BaselineConfig, mapper: str) -> BaselineResult:
    import pycolmap

    start = time.perf_counter()
    seq = SequenceFrames.from_table(frames)
    with tempfile.TemporaryDirectory(prefix=f"syncpose-{mapper}-") as tmp:
        work = Path(tmp)
        database, root, names, info = _front_end(seq, work, conf)
        (work / "sparse").mkdir()
        t0 = time.perf_counter()
        models = (_incremental if mapper == "colmap" else _global)(database, root, work / "sparse", conf)
        info["map_s"] = round(time.perf_counter() - t0, 3)
        sizes = sorted((m.num_reg_images() for m in models.values()), reverse=True)
        info.update({"models": len(models), "model_sizes": sizes, "pycolmap": pycolmap.__version__})
        if not models or sizes[0] == 0:
            raise BaselineError(f"no model could be reconstructed from {len(names)} frames")
        largest = max(models.values(), key=lambda m: m.num_reg_images())
        ratios = depth_scale_ratios(largest, seq, names, conf.colmap.max_depth_m)
        info["scale_observations"] = int(len(ratios))
        if len(ratios) < conf.colmap.min_scale_observations:
            raise BaselineError(
                f"only {len(ratios)} triangulated observations have sensor depth "
                f"(need {conf.colmap.min_scale_observations}); the metric scale cannot be recovered"
            )
        scale = float(np.median(ratios))
        info["scale"] = scale
        info["scale_mad"] = float(np.median(np.abs(ratios - scale)) / scale)  # relative spread of the ratios
        poses = _poses_from_model(largest, names, scale)
    info["registered"] = int(np.isfinite(poses).all(axis=(1, 2)).sum())
    info["frames"] = len(seq)
    runtime = time.perf_counter() - start
    log.info("%s %s: %d/%d frames registered in the largest of %d models, scale %.4f (%d observations), %.1f s",
             mapper, seq.sequence, info["registered"], len(seq), len(models), scale, len(ratios), runtime)
    return BaselineResult(poses, info, runtime)


def estimate_colmap(frames: pa.Table, config: BaselineConfig) -> BaselineResult:
    """COLMAP incremental SfM, metric scale from depth (see the module docstring)."""
    return _run(frames, config, "colmap")


def estimate_glomap(frames: pa.Table, config: BaselineConfig) -> BaselineResult:
    """GLOMAP global SfM (pycolmap's global mapper) with the same front end and scale recovery."""
    return _run(frames, config, "glomap")
