"""Training clips: N frames of one RGB-D sequence at a frame spacing, read from frames manifests.

The sampler sees only frame counts and the loader only colour, depth and intrinsics: no pose label is
read for training. Held-aside clips come from the tail of each sequence (never sampled for training);
only their evaluation may ask for ground truth (:func:`clip_ground_truth`).
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from dataclasses import dataclass

import cv2
import numpy as np
import pyarrow as pa
import torch

from manifests import column_to_matrices
from stages.common import InputError
from stages.common.rgbd import Camera, load_colour, load_depth, undistortion_maps

#: Columns of a frames manifest a training clip reads (ground truth is not among them).
CLIP_COLUMNS = ("sequence", "index", "rgb_path", "depth_path", "width", "height", "fx", "fy", "cx", "cy",
                "depth_scale", "k1", "k2", "p1", "p2", "k3")


@dataclass(frozen=True)
class ClipSpec:
    """Which frames make a clip: ``indices`` (row positions in the sequence's frames table, increasing)."""

    sequence: str
    indices: tuple[int, ...]


@dataclass
class Clip:
    """images: [N x 3 x H x W] float in [0, 1]; depth: [N x H x W] metres (0 = invalid);
    intrinsics: [N x 3 x 3] of the resized, undistorted images."""

    spec: ClipSpec
    images: torch.Tensor
    depth: torch.Tensor
    intrinsics: torch.Tensor


def frames_fingerprint(tables: list[pa.Table]) -> str:
    """A digest of what the sampler can draw: per sequence its frames' names, paths, times and cameras."""
    digest = hashlib.sha256()
    for table in sorted(tables, key=lambda t: t.column("sequence")[0].as_py() if t.num_rows else ""):
        for name in CLIP_COLUMNS + ("timestamp",):
            if name in table.column_names:
                digest.update(name.encode())
                digest.update(str(table.column(name).to_pylist()).encode())
    return digest.hexdigest()[:32]


class ClipSampler:
    """Random clips of ``views`` frames ``spacing`` apart (uniform in [min, max] per clip).

    Each sequence of n frames keeps its last ``round(holdout_fraction * n)`` frames aside (when that tail
    can hold one clip at the minimum spacing, else nothing is held aside for it). Training clips are drawn
    from the rest, a sequence with probability proportional to its training frames.
    """

    def __init__(self, lengths: dict[str, int], views: int, spacing: tuple[int, int], holdout_fraction: float = 0.0):
        self.views = views
        self.spacing = (int(spacing[0]), int(spacing[1]))
        self.lengths = dict(sorted(lengths.items()))
        min_span = (views - 1) * self.spacing[0] + 1
        self.train_frames: dict[str, int] = {}
        self.holdout: dict[str, tuple[int, int]] = {}  # sequence -> [start, end) of its held-aside tail
        for name, n in self.lengths.items():
            hold = int(round(holdout_fraction * n))
            if hold < min_span or n - hold < min_span:
                hold = 0
            if n - hold >= min_span:
                self.train_frames[name] = n - hold
            if hold:
                self.holdout[name] = (n - hold, n)
        if not self.train_frames:
            raise ValueError(
                f"no sequence is long enough for clips of {views} views {self.spacing[0]} frame(s) apart "
                f"({min_span} frames needed; lengths {self.lengths})")
        self._names = list(self.train_frames)
        weights = np.array([self.train_frames[n] for n in self._names], dtype=np.float64)
        self._probs = weights / weights.sum()

    def _clip(self, rng: np.random.Generator, name: str, start: int, end: int) -> ClipSpec:
        frames = end - start
        max_spacing = min(self.spacing[1], (frames - 1) // (self.views - 1))
        spacing = int(rng.integers(self.spacing[0], max_spacing + 1))
        span = (self.views - 1) * spacing
        first = start + int(rng.integers(0, frames - span))
        return ClipSpec(name, tuple(first + k * spacing for k in range(self.views)))

    def sample(self, rng: np.random.Generator) -> ClipSpec:
        """One training clip (never touching a held-aside tail)."""
        name = self._names[int(rng.choice(len(self._names), p=self._probs))]
        return self._clip(rng, name, 0, self.train_frames[name])

    def heldout_clips(self, count: int, seed: int) -> list[ClipSpec]:
        """``count`` clips from the held-aside tails, the same for the same seed (round robin over sequences)."""
        names = list(self.holdout)
        if not names or count < 1:
            return []
        rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, 0xE7A1])
        return [self._clip(rng, names[k % len(names)], *self.holdout[names[k % len(names)]]) for k in range(count)]


def _resize_camera(camera: Camera, height: int, width: int) -> np.ndarray:
    """[3 x 3] K of the image resized to height x width (pixel centres: x' = (x + 0.5) * s - 0.5)."""
    sx, sy = width / camera.width, height / camera.height
    return np.array([[camera.fx * sx, 0.0, (camera.cx + 0.5) * sx - 0.5],
                     [0.0, camera.fy * sy, (camera.cy + 0.5) * sy - 0.5], [0.0, 0.0, 1.0]])


class ClipLoader:
    """Loads clips from frames tables: undistorts (when the frames record distortion), resizes and scales K.

    Colour is resized with area averaging; depth by nearest sampling (never blending a foreground and a
    background depth). A small cache keeps decoded, resized frames.
    """

    def __init__(self, tables: list[pa.Table], resolution: tuple[int, int], cache_frames: int = 512) -> None:
        self.resolution = (int(resolution[0]), int(resolution[1]))
        self.rows: dict[str, list[dict]] = {}
        for table in tables:
            cols = [c for c in CLIP_COLUMNS if c in table.column_names]
            rows = table.select(cols).to_pylist()
            if rows:
                self.rows[rows[0]["sequence"]] = rows
        self.cache_frames = cache_frames
        self._cache: OrderedDict[tuple[str, int], tuple[np.ndarray, np.ndarray, np.ndarray]] = OrderedDict()

    def lengths(self) -> dict[str, int]:
        return {name: len(rows) for name, rows in self.rows.items()}

    def frame(self, sequence: str, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rgb [H x W x 3] float32 in [0, 1], depth [H x W] metres, K [3 x 3]) at the loader's resolution."""
        key = (sequence, index)
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        row = self.rows[sequence][index]
        camera = Camera.from_row(row)
        rgb, depth = load_colour(row), load_depth(row)
        if rgb.shape[:2] != (camera.height, camera.width) or depth.shape != (camera.height, camera.width):
            raise InputError(row["rgb_path"], f"image size {rgb.shape[1]}x{rgb.shape[0]} (depth "
                             f"{depth.shape[1]}x{depth.shape[0]}) differs from the frames manifest's "
                             f"{camera.width}x{camera.height}")
        if camera.distortion is not None:
            map_x, map_y = undistortion_maps(camera)
            rgb = cv2.remap(rgb, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            depth = cv2.remap(depth, map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
        h, w = self.resolution
        rgb_small = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
        rows = np.minimum(((np.arange(h) + 0.5) * camera.height / h).astype(np.int64), camera.height - 1)
        cols = np.minimum(((np.arange(w) + 0.5) * camera.width / w).astype(np.int64), camera.width - 1)
        depth_small = np.ascontiguousarray(depth[rows[:, None], cols[None, :]], dtype=np.float32)
        out = (rgb_small, depth_small, _resize_camera(camera, h, w))
        if self.cache_frames > 0:
            self._cache[key] = out
            while len(self._cache) > self.cache_frames:
                self._cache.popitem(last=False)
        return out

    def load(self, spec: ClipSpec, device: torch.device | str = "cpu") -> Clip:
        frames = [self.frame(spec.sequence, i) for i in spec.indices]
        images = torch.from_numpy(np.stack([f[0] for f in frames])).permute(0, 3, 1, 2).contiguous()
        depth = torch.from_numpy(np.stack([f[1] for f in frames]))
        intrinsics = torch.from_numpy(np.stack([f[2] for f in frames])).float()
        return Clip(spec, images.to(device), depth.to(device), intrinsics.to(device))


def clip_ground_truth(tables: dict[str, pa.Table], spec: ClipSpec) -> np.ndarray | None:
    """[N x 4 x 4] world_from_cam of a held-aside clip's frames, or None when any of them lacks it.

    For evaluation only: training never calls this.
    """
    table = tables.get(spec.sequence)
    if table is None or "gt_world_from_cam" not in table.column_names:
        return None
    column = table.column("gt_world_from_cam").take(pa.array(list(spec.indices)))
    if column.null_count:
        return None
    poses, _ = column_to_matrices(column)
    return np.asarray(poses, dtype=np.float64)
