"""Reading one sequence (ETH3D layout or TUM RGB-D) into a sequences row and a frames table."""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from manifests import DISTORTION_FIELDS, matrices_to_column, to_table
from manifests.schemas import DEPTH_OFFSET_COLUMNS
from stages.common import InputError, interpolate_trajectory, read_tum_trajectory
from stages.common.progress import track

from .association import associate_timestamps
from .images import ImageInfo, check_colour, check_depth, image_info
from .intrinsics import TUM_DISTORTION, TUM_INTRINSICS, tum_camera_from_name
from .lists import read_associations, read_calibration, read_image_list
from .types import DATASET_KINDS, ETH3D_LAYOUT_KINDS, IngestConfig, IngestedSequence, SequenceRef

logger = logging.getLogger("syncpose.ingest")

PROGRESS_MIN_FRAMES = 200  # show a progress bar only where checking takes a noticeable time


@dataclass(frozen=True)
class _FramePair:
    """One rgb/depth pair before image checks; ``source`` says which list line it came from."""

    rgb_timestamp: float
    rgb_path: Path
    depth_timestamp: float
    depth_path: Path
    source: str


def _resolve(folder: Path, relative: str) -> Path:
    """``folder / relative`` normalised; the list parsers already refused entries that leave ``folder``."""
    return Path(os.path.normpath(folder / relative))


def _pairs_from_associations(folder: Path) -> list[_FramePair]:
    """ETH3D layout: the frame list is associated.txt, cross-checked against rgb.txt / depth.txt."""
    assoc_path = folder / "associated.txt"
    if not assoc_path.is_file():
        raise InputError(assoc_path, "file does not exist: the ETH3D layout lists its rgb/depth pairs there")
    entries = read_associations(assoc_path)
    for list_name, ts_of, path_of in (
        ("rgb.txt", lambda e: e.rgb_timestamp, lambda e: e.rgb_path),
        ("depth.txt", lambda e: e.depth_timestamp, lambda e: e.depth_path),
    ):
        list_path = folder / list_name
        if not list_path.is_file():
            continue
        listed = {e.path: e.timestamp for e in read_image_list(list_path)}
        for entry in entries:
            ts = listed.get(path_of(entry))
            if ts is None:
                raise InputError(assoc_path, f"line {entry.line}: {path_of(entry)} is not listed in {list_name}")
            if abs(ts - ts_of(entry)) > 1e-6:
                raise InputError(
                    assoc_path,
                    f"line {entry.line}: timestamp {ts_of(entry):.6f} of {path_of(entry)} disagrees with {list_name} ({ts:.6f})",
                )
    return [
        _FramePair(
            e.rgb_timestamp,
            _resolve(folder, e.rgb_path),
            e.depth_timestamp,
            _resolve(folder, e.depth_path),
            f"associated.txt line {e.line}",
        )
        for e in entries
    ]


def _pairs_by_timestamp(folder: Path, max_dt: float) -> list[_FramePair]:
    """TUM layout: associate rgb.txt and depth.txt by nearest timestamp (|dt| < max_dt)."""
    rgb = read_image_list(folder / "rgb.txt")
    depth = read_image_list(folder / "depth.txt")
    pairs = associate_timestamps(
        np.array([e.timestamp for e in rgb]), np.array([e.timestamp for e in depth]), max_dt
    )
    if not pairs:
        raise InputError(
            folder, f"no rgb/depth pairs within {max_dt * 1000:.0f} ms of each other in rgb.txt and depth.txt"
        )
    unpaired = len(rgb) - len(pairs)
    if unpaired:
        logger.warning("%s: %d of %d rgb images have no depth within %.0f ms", folder.name, unpaired, len(rgb), max_dt * 1000)
    return [
        _FramePair(
            rgb[i].timestamp,
            _resolve(folder, rgb[i].path),
            depth[j].timestamp,
            _resolve(folder, depth[j].path),
            f"rgb.txt line {rgb[i].line} / depth.txt line {depth[j].line}",
        )
        for i, j in pairs
    ]


Distortion = tuple[float, float, float, float, float] | None


def _intrinsics(folder: Path, dataset: str, conf: IngestConfig) -> tuple[tuple[float, float, float, float], Distortion]:
    """Explicit config > calibration.txt > (TUM only) the Freiburg camera named by the folder.

    Returns the pinhole intrinsics and the plumb-bob distortion where the source gives one (TUM fr1/fr2).
    """
    calibration = folder / "calibration.txt"
    if conf.intrinsics is not None:
        if calibration.is_file():
            logger.info("%s: explicit intrinsics %s override %s", folder.name, conf.intrinsics, calibration)
        return conf.intrinsics, None
    if calibration.is_file():
        return read_calibration(calibration), None
    if dataset != "tum":
        raise InputError(calibration, "file does not exist: calibration 'fx fy cx cy' is needed (or pass explicit intrinsics)")
    camera = tum_camera_from_name(folder.name)
    if camera is None:
        raise InputError(
            folder,
            f"cannot tell the TUM camera from the folder name {folder.name!r} (expected freiburg1/2/3 or fr1/2/3); "
            "add calibration.txt or pass explicit intrinsics",
        )
    return TUM_INTRINSICS[camera], TUM_DISTORTION.get(camera)


def _checked(path: Path, source: str, mode: str, check: Any) -> ImageInfo | None:
    """image_info + a kind check; errors say which list line referenced the image."""
    try:
        info = image_info(path, mode)
        if info is not None:
            check(path, info)
        return info
    except InputError as exc:
        raise InputError(exc.path, f"{exc.problem} (listed in {source})") from exc


def _image_size(pairs: list[_FramePair], mode: str) -> tuple[int, int]:
    """Check every image as ``mode`` asks; all frames must share one size. Returns (width, height)."""
    size: tuple[int, int] | None = None
    items = track(pairs, "checking images") if len(pairs) >= PROGRESS_MIN_FRAMES else pairs
    for index, pair in enumerate(items):
        rgb = _checked(pair.rgb_path, pair.source, mode, check_colour)
        depth = _checked(pair.depth_path, pair.source, mode, check_depth)
        if rgb is None or depth is None:  # mode "none": existence only, except the first frame
            if index > 0:
                continue
            rgb = _checked(pair.rgb_path, pair.source, "decode", check_colour)
            depth = _checked(pair.depth_path, pair.source, "decode", check_depth)
            assert rgb is not None and depth is not None
        if (rgb.width, rgb.height) != (depth.width, depth.height):
            raise InputError(
                pair.depth_path,
                f"depth is {depth.width}x{depth.height} but its colour image {pair.rgb_path.name} is "
                f"{rgb.width}x{rgb.height} (listed in {pair.source})",
            )
        if size is None:
            size = (rgb.width, rgb.height)
        elif (rgb.width, rgb.height) != size:
            raise InputError(
                pair.rgb_path,
                f"image is {rgb.width}x{rgb.height} but the sequence's first frame is {size[0]}x{size[1]} "
                f"(listed in {pair.source})",
            )
    assert size is not None
    return size


def _ground_truth(folder: Path, timestamps: np.ndarray, conf: IngestConfig) -> list[list[float] | None]:
    """groundtruth.txt interpolated at ``timestamps`` [N]; None where it does not cover a frame."""
    gt_path = folder / "groundtruth.txt"
    if not gt_path.is_file():
        return [None] * len(timestamps)
    poses, valid = interpolate_trajectory(read_tum_trajectory(gt_path), timestamps, max_gap=conf.gt_max_gap, hold_ends=False)
    if not valid.any():
        logger.warning("%s: ground truth covers none of the %d frames", gt_path, len(timestamps))
    return matrices_to_column([p if ok else None for p, ok in zip(poses, valid)])


def ingest_sequence(ref: SequenceRef, dataset: str, conf: IngestConfig | None = None) -> IngestedSequence:
    """Read, check and describe one sequence.

    ``dataset`` "eth3d", "folder" and "demo" read the ETH3D layout (associated.txt, calibration.txt);
    "tum" associates rgb.txt and depth.txt by timestamp and takes intrinsics from the camera name.

    Returns:
        The sequences row (status "ok") and the frames table, one row per frame in time order.

    Raises:
        InputError: bad input; the message names the file and the problem.
        ValueError: unknown ``dataset`` kind.
    """
    conf = conf or IngestConfig()
    if dataset not in DATASET_KINDS:
        raise ValueError(f"unknown dataset kind {dataset!r}; expected one of {DATASET_KINDS}")
    folder = Path(ref.path).resolve()
    if not folder.is_dir():
        raise InputError(folder, "sequence folder does not exist")
    try:
        os.listdir(folder)
    except OSError as exc:
        raise InputError(folder, f"cannot read the sequence folder: {exc.strerror or exc}") from exc
    if not (folder / "rgb.txt").is_file() and not (folder / "associated.txt").is_file():
        raise InputError(folder, "not a sequence folder: no rgb.txt/associated.txt")
    warnings: list[str] = []
    if dataset in ETH3D_LAYOUT_KINDS:
        pairs = _pairs_from_associations(folder)
    else:
        pairs = _pairs_by_timestamp(folder, conf.max_association_dt)
    (fx, fy, cx, cy), distortion = _intrinsics(folder, dataset, conf)
    width, height = _image_size(pairs, conf.verify_images)
    timestamps = np.array([p.rgb_timestamp for p in pairs])
    gt = _ground_truth(folder, timestamps, conf)
    n = len(pairs)
    frames = to_table(
        "frames",
        {
            "sequence": [ref.name] * n,
            "index": list(range(n)),
            "timestamp": timestamps,
            "rgb_path": [p.rgb_path.as_posix() for p in pairs],
            "depth_path": [p.depth_path.as_posix() for p in pairs],
            "depth_timestamp": [p.depth_timestamp for p in pairs],
            "width": [width] * n,
            "height": [height] * n,
            "fx": [fx] * n,
            "fy": [fy] * n,
            "cx": [cx] * n,
            "cy": [cy] * n,
            "depth_scale": [conf.depth_scale] * n,
            "gt_world_from_cam": gt,
            **{name: [None if distortion is None else distortion[k]] * n for k, name in enumerate(DISTORTION_FIELDS)},
        },
    )
    has_gt = (folder / "groundtruth.txt").is_file()
    row = {
        "name": ref.name,
        "dataset": dataset,
        "split": ref.split,
        "source": folder.as_posix(),
        "num_frames": n,
        "width": width,
        "height": height,
        "fx": fx,
        "fy": fy,
        "cx": cx,
        "cy": cy,
        "depth_scale": conf.depth_scale,
        "has_ground_truth": has_gt,
        "status": "ok",
        "error": None,
        **dict.fromkeys(DEPTH_OFFSET_COLUMNS),  # filled by the depth offset estimate (depth_calibration)
    }
    covered = sum(v is not None for v in gt)
    logger.info(
        "%s: %d frames %dx%d%s", ref.name, n, width, height, f", ground truth at {covered}" if has_gt else ", no ground truth"
    )
    return IngestedSequence(row, frames, warnings)


def failed_sequence_row(ref: SequenceRef, dataset: str, error: str) -> dict[str, Any]:
    """A sequences row (status "failed") for a sequence that could not be ingested."""
    folder = Path(ref.path).resolve()
    return {
        "name": ref.name,
        "dataset": dataset,
        "split": ref.split,
        "source": folder.as_posix(),
        "num_frames": 0,
        "width": None,
        "height": None,
        "fx": None,
        "fy": None,
        "cx": None,
        "cy": None,
        "depth_scale": None,
        "has_ground_truth": (folder / "groundtruth.txt").is_file(),
        "status": "failed",
        "error": str(error),
        **dict.fromkeys(DEPTH_OFFSET_COLUMNS),
    }
