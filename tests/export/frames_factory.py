"""Small synthetic FRAMES / POSES tables with known poses, for the export and evaluate tests."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
from scipy.spatial.transform import Rotation

from manifests import matrices_to_column, to_table

INTRINSICS = (525.0, 523.5, 319.25, 239.75)  # fx fy cx cy, ETH3D convention
SIZE = (640, 480)
DEPTH_SCALE = 5000.0


def random_trajectory(n: int, rng: np.random.Generator, step_m: float = 0.05, step_deg: float = 3.0) -> np.ndarray:
    """[n x 4 x 4] world_from_cam: a random walk in position and orientation (not planar, not collinear)."""
    poses = np.tile(np.eye(4), (n, 1, 1))
    rot = Rotation.from_rotvec(rng.normal(size=3))
    pos = rng.normal(size=3)
    for i in range(n):
        poses[i, :3, :3] = rot.as_matrix()
        poses[i, :3, 3] = pos
        rot = Rotation.from_rotvec(np.radians(step_deg) * rng.normal(size=3)) * rot
        pos = pos + step_m * rng.normal(size=3)
    return poses


def make_frames(
    root: Path,
    gt: np.ndarray | Sequence[np.ndarray | None] | None,
    *,
    n: int | None = None,
    sequence: str = "seq_a",
    t0: float = 1000.0,
    dt: float = 1.0 / 30,
    intrinsics: Sequence[tuple[float, float, float, float]] | tuple[float, float, float, float] = INTRINSICS,
    size: tuple[int, int] = SIZE,
    depth_scale: float = DEPTH_SCALE,
) -> pa.Table:
    """A FRAMES table of one sequence under ``root/<sequence>/{rgb,depth}/`` (the files are not created).

    ``gt`` gives the ground truth per frame (None entries for frames without it, or None for none at all).
    ``intrinsics`` is one (fx, fy, cx, cy) for every frame, or one per frame.
    """
    if gt is None:
        assert n is not None
        gt_list: list[np.ndarray | None] = [None] * n
    else:
        gt_list = list(gt)
    n = len(gt_list)
    per_frame = list(intrinsics) if isinstance(intrinsics[0], (tuple, list)) else [intrinsics] * n
    ts = t0 + dt * np.arange(n)
    seq_dir = Path(root) / sequence
    return to_table(
        "frames",
        {
            "sequence": [sequence] * n,
            "index": list(range(n)),
            "timestamp": ts.tolist(),
            "rgb_path": [str(seq_dir / "rgb" / f"{t:.6f}.png") for t in ts],
            "depth_path": [str(seq_dir / "depth" / f"{t:.6f}.png") for t in ts],
            "depth_timestamp": (ts + 0.002).tolist(),
            "width": [size[0]] * n,
            "height": [size[1]] * n,
            "fx": [k[0] for k in per_frame],
            "fy": [k[1] for k in per_frame],
            "cx": [k[2] for k in per_frame],
            "cy": [k[3] for k in per_frame],
            "depth_scale": [depth_scale] * n,
            "gt_world_from_cam": matrices_to_column(gt_list),
        },
    )


def make_poses(frames: pa.Table, world_from_cam: np.ndarray, keep: Sequence[int] | None = None,
               method: str = "syncmatch", pass_: int = 0) -> pa.Table:
    """A POSES table giving ``world_from_cam[i]`` to frame i, for the frame indices in ``keep`` (all if None)."""
    n = frames.num_rows
    keep = list(range(n)) if keep is None else list(keep)
    ts = frames.column("timestamp").to_pylist()
    return to_table(
        "poses",
        {
            "sequence": [frames.column("sequence")[0].as_py()] * len(keep),
            "frame_index": keep,
            "timestamp": [ts[i] for i in keep],
            "world_from_cam": matrices_to_column(np.asarray(world_from_cam)[keep]),
            "method": [method] * len(keep),
            "pass": [pass_] * len(keep),
            "confidence": [1.0] * len(keep),
        },
    )


def frames_from_tum_sample(folder: Path, max_gap: float = 1.0 / 75) -> tuple[pa.Table, np.ndarray]:
    """FRAMES of the real TUM sample (rgb associated to depth by nearest timestamp, |dt| < 20 ms) with the
    ground truth interpolated at the rgb timestamps; also returns the [N] bool has-ground-truth mask."""
    from stages.common import interpolate_trajectory, read_tum_trajectory

    def read_list(name: str) -> tuple[np.ndarray, list[str]]:
        stamps, paths = [], []
        for line in (folder / name).read_text().splitlines():
            if line.strip() and not line.startswith("#"):
                t, p = line.split()[:2]
                stamps.append(float(t))
                paths.append(str(folder / p))
        return np.asarray(stamps), paths

    rgb_ts, rgb_paths = read_list("rgb.txt")
    depth_ts, depth_paths = read_list("depth.txt")
    nearest = np.abs(rgb_ts[:, None] - depth_ts[None, :]).argmin(axis=1)
    keep = np.abs(rgb_ts - depth_ts[nearest]) < 0.02
    rgb_ts, nearest = rgb_ts[keep], nearest[keep]
    rgb_paths = [p for p, k in zip(rgb_paths, keep) if k]
    gt_traj = read_tum_trajectory(folder / "groundtruth.txt")
    gt, valid = interpolate_trajectory(gt_traj, rgb_ts, max_gap=max_gap)
    n = len(rgb_ts)
    fx, fy, cx, cy = 517.306408, 516.469215, 318.643040, 255.313989
    table = to_table(
        "frames",
        {
            "sequence": ["rgbd_dataset_freiburg1_rpy"] * n,
            "index": list(range(n)),
            "timestamp": rgb_ts.tolist(),
            "rgb_path": rgb_paths,
            "depth_path": [depth_paths[j] for j in nearest],
            "depth_timestamp": depth_ts[nearest].tolist(),
            "width": [640] * n,
            "height": [480] * n,
            "fx": [fx] * n,
            "fy": [fy] * n,
            "cx": [cx] * n,
            "cy": [cy] * n,
            "depth_scale": [5000.0] * n,
            "gt_world_from_cam": matrices_to_column([g if v else None for g, v in zip(gt, valid)]),
        },
    )
    return table, valid
