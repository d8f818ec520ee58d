"""Tiny synthetic sequences in the ETH3D and TUM layouts, with known poses, for the ingest tests."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from stages.common import matrix_to_quat_xyzw

CALIBRATION = (20.0, 21.0, 15.5, 11.5)
WIDTH, HEIGHT = 32, 24


def known_pose(t: float) -> np.ndarray:
    """world_from_cam [4 x 4] at time t: moves 1 m/s along x, turns 10 deg/s about z."""
    angle = np.deg2rad(10.0 * t)
    pose = np.eye(4)
    pose[:3, :3] = [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
    pose[:3, 3] = [1.0 * t, 0.5, -0.25]
    return pose


def write_groundtruth(path: Path, timestamps: np.ndarray) -> None:
    """A TUM-format groundtruth.txt sampling :func:`known_pose` at ``timestamps``."""
    lines = ["# ground truth trajectory", "# timestamp tx ty tz qx qy qz qw"]
    for t in timestamps:
        pose = known_pose(float(t))
        q = matrix_to_quat_xyzw(pose[:3, :3])
        values = list(pose[:3, 3]) + list(q)
        lines.append(f"{t:.6f} " + " ".join(f"{v:.9f}" for v in values))
    path.write_text("\n".join(lines) + "\n")


def write_rgb(path: Path, width: int = WIDTH, height: int = HEIGHT, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), rng.integers(0, 256, (height, width, 3), dtype=np.uint8))


def write_depth(path: Path, width: int = WIDTH, height: int = HEIGHT, seed: int = 0, dtype: type = np.uint16) -> None:
    rng = np.random.default_rng(seed + 1000)
    high = 20000 if dtype == np.uint16 else 255
    depth = rng.integers(0, high, (height, width), dtype=dtype)
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), depth)


def frame_timestamps(num_frames: int, t0: float = 1000.0, dt: float = 0.1) -> np.ndarray:
    return t0 + dt * np.arange(num_frames)


def write_eth3d_sequence(
    root: Path,
    name: str = "seq_a",
    num_frames: int = 4,
    width: int = WIDTH,
    height: int = HEIGHT,
    groundtruth: bool = True,
    calibration: tuple[float, float, float, float] | None = CALIBRATION,
    t0: float = 1000.0,
) -> Path:
    """An ETH3D-layout sequence folder ``root/name``: rgb/, depth/, the lists, calibration, ground truth.

    Depth timestamps equal the rgb ones plus 1 ms; ground truth samples :func:`known_pose` at exactly
    the image timestamps.
    """
    folder = root / name
    folder.mkdir(parents=True)
    stamps = frame_timestamps(num_frames, t0)
    rgb_lines, depth_lines, assoc_lines = ["# color images", "# timestamp filename"], ["# depth maps", "# timestamp filename"], []
    for k, t in enumerate(stamps):
        td = t + 0.001
        rgb_rel, depth_rel = f"rgb/{t:.6f}.png", f"depth/{td:.6f}.png"
        write_rgb(folder / rgb_rel, width, height, seed=k)
        write_depth(folder / depth_rel, width, height, seed=k)
        rgb_lines.append(f"{t:.6f} {rgb_rel}")
        depth_lines.append(f"{td:.6f} {depth_rel}")
        assoc_lines.append(f"{t:.6f} {rgb_rel} {td:.6f} {depth_rel}")
    (folder / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (folder / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (folder / "associated.txt").write_text("\n".join(assoc_lines) + "\n")
    if calibration is not None:
        (folder / "calibration.txt").write_text(" ".join(f"{v}" for v in calibration) + "\n")
    if groundtruth:
        write_groundtruth(folder / "groundtruth.txt", stamps)
    return folder


def write_tum_sequence(
    root: Path,
    name: str = "rgbd_dataset_freiburg3_fake",
    rgb_ts: np.ndarray | None = None,
    depth_ts: np.ndarray | None = None,
    groundtruth_ts: np.ndarray | None = None,
) -> Path:
    """A TUM-layout sequence (rgb.txt, depth.txt, no associated.txt, no calibration.txt)."""
    folder = root / name
    folder.mkdir(parents=True)
    rgb_ts = frame_timestamps(4, dt=1 / 30) if rgb_ts is None else rgb_ts
    depth_ts = rgb_ts + 0.005 if depth_ts is None else depth_ts
    for list_name, sub, stamps, writer in (
        ("rgb.txt", "rgb", rgb_ts, write_rgb),
        ("depth.txt", "depth", depth_ts, write_depth),
    ):
        lines = [f"# {sub}", "# timestamp filename"]
        for k, t in enumerate(stamps):
            writer(folder / sub / f"{t:.6f}.png", seed=k)
            lines.append(f"{t:.6f} {sub}/{t:.6f}.png")
        (folder / list_name).write_text("\n".join(lines) + "\n")
    if groundtruth_ts is not None:
        write_groundtruth(folder / "groundtruth.txt", groundtruth_ts)
    return folder
