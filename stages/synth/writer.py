"""Write synthetic sequences to disk in the ETH3D SLAM layout, crash-safely and resumably.

Layout of one sequence folder (what ``stages.ingest`` reads for ETH3D)::

    rgb/<ts>.png        8-bit 3-channel colour        rgb.txt         "<ts> rgb/<ts>.png"
    depth/<ts>.png      16-bit, metres * 5000, 0 = invalid            depth.txt  "<ts> depth/<ts>.png"
    associated.txt      "<ts> rgb/<ts>.png <ts> depth/<ts>.png"
    calibration.txt     "fx fy cx cy" (pixel (0, 0) = centre of the top-left pixel)
    groundtruth.txt     TUM "timestamp tx ty tz qx qy qz qw", world_from_cam, at the image timestamps
    synth.json          config + seed + generator version; written last = the sequence is complete

A sequence is rendered into ``<root>/.<name>.partial`` and moved onto ``<root>/<name>`` with
``os.replace`` once complete; ``<root>/dataset_list_training.txt`` lists every sequence in ``root``.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from manifests.io import atomic_write_json, atomic_write_text
from stages.common import Trajectory, format_tum_trajectory
from stages.common.progress import track

from .camera_path import CameraPath
from .config import SynthConfig, config_from_dict, config_to_dict
from .families import FAMILIES, family_config
from .lighting import LightSchedule
from .render import Renderer, rotate
from .scene import SynthScene, build_scene, draw_room_size
from .sensor import ColorCamera, depth_sensor, depth_to_png_units, disparity_bias

logger = logging.getLogger("syncpose.synth")

SYNTH_VERSION = 2  # 2: a rolling-shutter image keeps its rolling shutter under motion blur (sensor._motion_blur)
MARKER = "synth.json"
DATASET_LIST = "dataset_list_training.txt"
DEMO_SEED_FAMILIES: tuple[tuple[str, str, int], ...] = (
    ("demo_easy", "easy", 60),
    ("demo_fast_motion", "fast_motion", 40),
    ("demo_lighting_change", "lighting_change", 40),
)
DEMO_SEQUENCES: tuple[str, ...] = tuple(name for name, _, _ in DEMO_SEED_FAMILIES)
DEMO_RESOLUTION = (320, 240)


class SynthOutputError(FileExistsError):
    """An output folder already holds something other than this exact sequence."""


def derive_seed(*parts: int) -> int:
    """A 32-bit seed from integers (stable across processes and platforms)."""
    return int(np.random.SeedSequence([int(p) & 0xFFFFFFFF for p in parts]).generate_state(1)[0])


def _rng(seed: int, stream: int, *more: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed & 0xFFFFFFFF, stream, *more]))


def frame_timestamps(config: SynthConfig) -> np.ndarray:
    """[N] frame times in seconds, start + i / fps rounded to the microsecond (as written in file names)."""
    ts = np.round(config.start_time_s + np.arange(config.num_frames) / config.fps, 6)
    if np.any(np.diff(ts) <= 0):
        raise ValueError(f"fps {config.fps} is too high for microsecond timestamps")
    return ts


def record_version(config: SynthConfig) -> int:
    """The generator version a sequence's record carries: the newest version that changed what ``config``
    renders (a sequence without motion-blurred rolling-shutter frames renders as in version 1, so a folder
    rendered then is still current and is not re-rendered)."""
    return SYNTH_VERSION if config.sensor.rolling_shutter_s > 0 and config.sensor.exposure_time_s > 0 else 1


def _record(config: SynthConfig, seed: int) -> dict[str, Any]:
    return {"generator": "syncpose.synth", "version": record_version(config), "seed": int(seed),
            "config": config_to_dict(config),
            "sensor_truth": sensor_truth(config)}


def sensor_truth(config: SynthConfig) -> dict[str, Any]:
    """The true sensor calibration errors of a config, for checking a self-calibration against them.

    colour_from_depth: [4 x 4] nested list (identity when colour and depth are one camera), with its
    translation_m (norm) and rotation_deg (angle); depth_scale: measured / true depth;
    depth_time_offset_s: depth time - colour time (the files carry the colour time);
    rolling_shutter_s: colour readout time top to bottom row; depth_distortion_*: see SensorConfig;
    covered_frames: indices of the frames taken with the lens covered (nothing to register).
    """
    sensor = config.sensor
    offset = colour_from_depth(config)
    offset = np.eye(4) if offset is None else offset
    angle = float(np.degrees(np.linalg.norm(cv2.Rodrigues(offset[:3, :3])[0])))
    return {
        "colour_from_depth": offset.tolist(),
        "colour_from_depth_translation_m": float(np.linalg.norm(offset[:3, 3])),
        "colour_from_depth_rotation_deg": angle,
        "depth_scale": float(sensor.depth_scale),
        "depth_time_offset_s": float(sensor.depth_time_offset_s),
        "rolling_shutter_s": float(sensor.rolling_shutter_s),
        "depth_distortion_radial_px": float(sensor.depth_distortion_radial_px),
        "depth_distortion_field_px": float(sensor.depth_distortion_field_px),
        "covered_frames": [i for i in range(config.num_frames) if sensor.covered(i, config.num_frames)],
    }


def read_sensor_truth(folder: Path) -> dict[str, Any]:
    """``sensor_truth`` of a rendered sequence folder, from its synth.json (derived from the recorded
    config, so folders written before the record carried it work too). Raises ValueError naming the file."""
    marker = Path(folder) / MARKER
    try:
        record = json.loads(marker.read_text(encoding="utf-8"))
        return sensor_truth(config_from_dict(record["config"]))
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise ValueError(f"{marker}: not a readable synthetic sequence record ({error})") from error


def _same_record(path: Path, record: dict[str, Any]) -> bool | None:
    """True/False whether ``path``'s marker matches ``record``; None if there is no readable marker."""
    marker = path / MARKER
    if not marker.is_file():
        return None
    try:
        found = json.loads(marker.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    keys = ("generator", "version", "seed")
    if not all(found.get(k) == record[k] for k in keys):
        return False
    try:  # compared as configs, so settings added later with their defaults match older records
        return config_from_dict(found.get("config") or {}) == config_from_dict(record["config"])
    except (TypeError, ValueError):
        return False


def update_dataset_list(out_root: Path, names: Sequence[str]) -> Path:
    """Merge ``names`` into ``out_root/dataset_list_training.txt`` (sorted, one per line); returns its path."""
    path = Path(out_root) / DATASET_LIST
    existing: set[str] = set()
    if path.is_file():
        existing = {line.strip() for line in path.read_text(encoding="utf-8").splitlines() if line.strip()}
    merged = sorted(existing | set(names))
    atomic_write_text(path, "".join(f"{n}\n" for n in merged))
    return path


def _project(world_from_cam: np.ndarray, intrinsics: tuple[float, float, float, float], points: np.ndarray) -> np.ndarray:
    """Pixel coordinates [N x 2] of world points [N x 3] (points behind the camera map to NaN-free dummies)."""
    fx, fy, cx, cy = intrinsics
    R, t = world_from_cam[:3, :3].astype(np.float32), world_from_cam[:3, 3].astype(np.float32)
    pc = rotate(R.T, points - t[None])
    z = np.maximum(pc[:, 2], 1e-3)
    return np.stack([fx * pc[:, 0] / z + cx, fy * pc[:, 1] / z + cy], axis=1)


@dataclass
class SequenceSetup:
    """Everything deterministic about a sequence before its frames are rendered.

    timestamps: [N] seconds (as in the file names); rel_times: [N] seconds from the first frame;
    poses: [N x 4 x 4] world_from_cam ground truth at those times.
    """

    config: SynthConfig
    seed: int
    timestamps: np.ndarray
    rel_times: np.ndarray
    path: CameraPath
    scene: SynthScene
    schedule: LightSchedule
    poses: np.ndarray


def prepare_sequence(config: SynthConfig, seed: int) -> SequenceSetup:
    """Build the room, the camera path and the light schedule of sequence ``seed`` (no rendering)."""
    ts = frame_timestamps(config)
    rel = ts - config.start_time_s
    duration = float(rel[-1]) if len(rel) > 1 else 1.0 / config.fps
    rng_scene, rng_path, rng_light = _rng(seed, 1), _rng(seed, 2), _rng(seed, 3)
    room = draw_room_size(config.scene, rng_scene)
    path = CameraPath(config.trajectory, room[:2], duration, rng_path)
    dense = path.positions(np.arange(-0.1, duration + 0.1, 0.05))
    scene = build_scene(config.scene, room, dense[:, :2], float(dense[:, 2].min()), rng_scene)
    schedule = LightSchedule(config.scene, len(scene.lights), duration, rng_light)
    return SequenceSetup(config, seed, ts, rel, path, scene, schedule, path.world_from_cam(rel))


def colour_from_depth(config: SynthConfig) -> np.ndarray | None:
    """The depth camera's pose in the colour camera's frame [4 x 4], or None when they coincide."""
    t = np.asarray(config.sensor.depth_offset_m, dtype=np.float64)
    angles = np.radians(np.asarray(config.sensor.depth_offset_deg, dtype=np.float64))
    if not t.any() and not angles.any():
        return None
    offset = np.eye(4)
    offset[:3, :3] = cv2.Rodrigues(angles)[0]
    offset[:3, 3] = t
    return offset


def _render_into(folder: Path, config: SynthConfig, seed: int, name: str) -> None:
    """Render every frame and the text files of one sequence into ``folder`` (which exists, empty)."""
    setup = prepare_sequence(config, seed)
    ts, rel, path, poses = setup.timestamps, setup.rel_times, setup.path, setup.poses
    K = config.intrinsics
    renderer = Renderer(setup.scene, K, config.width, config.height, shadows=config.scene.shadows, ambient=config.scene.ambient)
    camera = ColorCamera(config.sensor, 1.0 / config.fps)
    schedule = setup.schedule
    (folder / "rgb").mkdir()
    (folder / "depth").mkdir()
    names = [f"{t:.6f}" for t in ts]
    sensor = config.sensor
    depth_offset = colour_from_depth(config)
    bias = disparity_bias(sensor, config.width, config.height, _rng(seed, 5))  # fixed per sensor
    # Rows of a rolling-shutter image, relative to the frame time (the middle row at the timestamp).
    row_times = (np.arange(config.height) / max(config.height - 1, 1) - 0.5) * sensor.rolling_shutter_s
    own_depth_view = depth_offset is not None or sensor.depth_time_offset_s != 0 or sensor.rolling_shutter_s > 0
    for i in track(range(config.num_frames), description=f"Rendering {name}", total=config.num_frames):
        t_i = float(rel[i])
        colour_pose = path.world_from_cam(t_i + row_times) if sensor.rolling_shutter_s > 0 else poses[i]
        frame = renderer.render(colour_pose, schedule(t_i))
        rng_frame = _rng(seed, 4, i)
        depth_frame = frame
        if own_depth_view:  # depth from its own (global-shutter) camera, at its own time
            t_depth = t_i + sensor.depth_time_offset_s
            depth_pose = poses[i] if sensor.depth_time_offset_s == 0 else path.world_from_cam(np.array([t_depth]))[0]
            if depth_offset is not None:
                depth_pose = depth_pose @ depth_offset
            depth_frame = renderer.render(depth_pose, schedule(t_depth))
        depth = depth_sensor(depth_frame, sensor, K[0], rng_frame, bias)

        def project_at(points: np.ndarray, tau: float, t0: float = float(rel[i])) -> np.ndarray:
            return _project(path.world_from_cam(np.array([t0 + tau]))[0], K, points)

        if sensor.covered(i, config.num_frames):  # lens covered: read noise on black, no depth
            dark = np.abs(rng_frame.normal(0.0, 2.0, (config.height, config.width, 1))) + 1.0
            rgb = np.repeat(np.clip(np.rint(dark), 0, 255).astype(np.uint8), 3, axis=2)
            depth = np.zeros_like(depth)
        else:
            rgb = camera.capture(frame, rng_frame, project_at)
        if not cv2.imwrite(str(folder / "rgb" / f"{names[i]}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
            raise OSError(f"{folder / 'rgb' / names[i]}.png: cannot write image")
        if not cv2.imwrite(str(folder / "depth" / f"{names[i]}.png"), depth_to_png_units(depth)):
            raise OSError(f"{folder / 'depth' / names[i]}.png: cannot write image")
    fx, fy, cx, cy = K
    (folder / "calibration.txt").write_text(f"{fx!r} {fy!r} {cx!r} {cy!r}\n", encoding="utf-8")
    (folder / "rgb.txt").write_text("# timestamp filename\n" + "".join(f"{n} rgb/{n}.png\n" for n in names), encoding="utf-8")
    (folder / "depth.txt").write_text("# timestamp filename\n" + "".join(f"{n} depth/{n}.png\n" for n in names), encoding="utf-8")
    (folder / "associated.txt").write_text("".join(f"{n} rgb/{n}.png {n} depth/{n}.png\n" for n in names), encoding="utf-8")
    (folder / "groundtruth.txt").write_text(
        "# timestamp tx ty tz qx qy qz qw\n" + format_tum_trajectory(Trajectory(ts, poses)), encoding="utf-8"
    )


def write_sequence(out_dir: Path, config: SynthConfig, seed: int, *, overwrite: bool = False, update_list: bool = True) -> Path:
    """Render one sequence into the folder ``out_dir`` (ETH3D layout); returns ``out_dir``.

    Skips a finished sequence with the same config, seed and generator version ("Skipping <name>:
    already rendered"). Raises ``SynthOutputError`` if ``out_dir`` holds anything else, unless
    ``overwrite``. ``update_list`` merges the name into the parent's ``dataset_list_training.txt``.
    """
    out_dir = Path(out_dir)
    root, name = out_dir.parent, out_dir.name
    record = _record(config, seed)
    if out_dir.exists():
        same = _same_record(out_dir, record)
        if same and not overwrite:
            logger.info("Skipping %s: already rendered", name)
            if update_list:
                update_dataset_list(root, [name])
            return out_dir
        if not overwrite:
            why = "a sequence rendered with a different config/seed/version" if same is False else "something that is not a finished synthetic sequence"
            raise SynthOutputError(f"{out_dir}: already holds {why}; re-render it with `syncpose synth --force` (overwrite=True)")
    root.mkdir(parents=True, exist_ok=True)
    partial = root / f".{name}.partial"
    if partial.exists():
        logger.info("Removing the unfinished %s from an earlier run", partial)
        shutil.rmtree(partial)
    partial.mkdir()
    _render_into(partial, config, seed, name)
    atomic_write_json(partial / MARKER, record)  # last: its presence means the folder is complete
    if out_dir.exists():
        old = root / f".{name}.old"
        if old.exists():
            shutil.rmtree(old)
        os.replace(out_dir, old)
        os.replace(partial, out_dir)
        shutil.rmtree(old)
    else:
        os.replace(partial, out_dir)
    if update_list:
        update_dataset_list(root, [name])
    logger.info("Wrote %s (%d frames, %dx%d, seed %d)", out_dir, config.num_frames, config.width, config.height, seed)
    return out_dir


def _log_summary(paths: list[Path], written_before: dict[Path, bool]) -> None:
    skipped = sum(1 for p in paths if written_before.get(p))
    logger.info("synth: %d written, %d skipped", len(paths) - skipped, skipped)


def _is_finished(path: Path, config: SynthConfig, seed: int) -> bool:
    return bool(_same_record(path, _record(config, seed)))


def write_sequences(out_root: Path, count: int, config: SynthConfig, seed: int, prefix: str = "synth", *,
                    overwrite: bool = False) -> list[Path]:
    """Render ``count`` sequences named ``<prefix>_00``, ``<prefix>_01``, ... (seeds derived from ``seed``)."""
    if count < 0:
        raise ValueError(f"count must be >= 0, got {count}")
    out_root = Path(out_root)
    width = max(2, len(str(count - 1)))
    logger.info("synth: %d sequences of %d frames at %dx%d, %.3g fps, seed %d -> %s", count, config.num_frames,
                config.width, config.height, config.fps, seed, out_root)
    jobs = [(out_root / f"{prefix}_{i:0{width}d}", derive_seed(seed, i)) for i in range(count)]
    before = {p: _is_finished(p, config, s) for p, s in jobs}
    paths = [write_sequence(p, config, s, overwrite=overwrite, update_list=False) for p, s in jobs]
    update_dataset_list(out_root, [p.name for p in paths])
    _log_summary(paths, before)
    return paths


def write_suite(out_root: Path, seed: int = 0, per_family: int = 1, num_frames: int | None = None, width: int | None = None,
                height: int | None = None, *, families: Sequence[str] = FAMILIES, fps: float | None = None,
                overwrite: bool = False) -> list[Path]:
    """Render the difficulty suite: ``per_family`` sequences per family, named ``<family>_00``, ...

    Seeds derive from ``seed``, the family name and the index, so adding a family or raising
    ``per_family`` leaves the other sequences unchanged.
    """
    out_root = Path(out_root)
    jobs = []
    for family in families:
        config = family_config(family, num_frames=num_frames, width=width, height=height, fps=fps)
        for i in range(per_family):
            jobs.append((out_root / f"{family}_{i:02d}", config, derive_seed(seed, zlib.crc32(family.encode()), i)))
    logger.info("synth suite: %s x %d, seed %d -> %s", ", ".join(families), per_family, seed, out_root)
    before = {p: _is_finished(p, c, s) for p, c, s in jobs}
    paths = [write_sequence(p, c, s, overwrite=overwrite, update_list=False) for p, c, s in jobs]
    update_dataset_list(out_root, [p.name for p in paths])
    _log_summary(paths, before)
    return paths


def demo_configs() -> list[tuple[str, SynthConfig]]:
    """The (name, config) of each demo sequence."""
    w, h = DEMO_RESOLUTION
    return [(name, family_config(family, num_frames=frames, width=w, height=h)) for name, family, frames in DEMO_SEED_FAMILIES]


def write_demo(out_root: Path, seed: int = 0, *, overwrite: bool = False) -> list[Path]:
    """The embedded demo dataset: ``DEMO_SEQUENCES`` (easy, fast motion, lighting change; 320x240)."""
    out_root = Path(out_root)
    jobs = [(out_root / name, config, derive_seed(seed, zlib.crc32(name.encode()))) for name, config in demo_configs()]
    logger.info("synth demo: %s, seed %d -> %s", ", ".join(DEMO_SEQUENCES), seed, out_root)
    before = {p: _is_finished(p, c, s) for p, c, s in jobs}
    paths = [write_sequence(p, c, s, overwrite=overwrite, update_list=False) for p, c, s in jobs]
    update_dataset_list(out_root, [p.name for p in paths])
    _log_summary(paths, before)
    return paths
