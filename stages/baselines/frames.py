"""Reading what a baseline needs from a FRAMES table: image paths, intrinsics, distortion, depth."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from manifests import DISTORTION_FIELDS


@dataclass(frozen=True)
class SequenceFrames:
    """One sequence's frames in index order.

    Intrinsics use ETH3D's pixel convention ((0, 0) is the centre of the top-left pixel); ``distortion``
    is OpenCV's plumb-bob (k1, k2, p1, p2, k3) or None when the images are undistorted.
    """

    sequence: str
    indices: np.ndarray  # [N] int
    timestamps: np.ndarray  # [N] float64 seconds
    rgb_paths: list[str]
    depth_paths: list[str]
    depth_scale: float  # depth PNG value per metre
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, float, float, float, float] | None

    def __len__(self) -> int:
        return len(self.indices)

    @property
    def K(self) -> np.ndarray:
        """[3 x 3] camera matrix (ETH3D pixel convention, which is also OpenCV's and Open3D's)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @classmethod
    def from_table(cls, frames: pa.Table) -> SequenceFrames:
        """Raises ValueError for an empty table, several sequences, or intrinsics that change per frame
        (every baseline here calibrates one camera per sequence)."""
        if frames.num_rows == 0:
            raise ValueError("the frames table is empty")
        names = frames.column("sequence").unique().to_pylist()
        if len(names) != 1:
            raise ValueError(f"frames table holds sequences {sorted(names)}, expected one")
        order = np.argsort(np.asarray(frames.column("index").to_numpy()), kind="stable")
        frames = frames.take(pa.array(order))
        cols = {c: frames.column(c).to_pylist() for c in ("width", "height", "fx", "fy", "cx", "cy", "depth_scale")}
        for name, values in cols.items():
            if len(set(values)) != 1:
                raise ValueError(f"{names[0]}: '{name}' changes between frames; one camera per sequence is expected")
        distortion = None
        if all(c in frames.column_names for c in DISTORTION_FIELDS):
            values = [frames.column(c)[0].as_py() for c in DISTORTION_FIELDS]
            if any(v is not None for v in values) and any(v not in (None, 0.0) for v in values):
                distortion = tuple(float(v or 0.0) for v in values)
        return cls(
            sequence=names[0],
            indices=np.asarray(frames.column("index").to_numpy(), dtype=np.int64),
            timestamps=np.asarray(frames.column("timestamp").to_numpy(), dtype=np.float64),
            rgb_paths=frames.column("rgb_path").to_pylist(),
            depth_paths=frames.column("depth_path").to_pylist(),
            depth_scale=float(cols["depth_scale"][0]),
            width=int(cols["width"][0]),
            height=int(cols["height"][0]),
            fx=float(cols["fx"][0]),
            fy=float(cols["fy"][0]),
            cx=float(cols["cx"][0]),
            cy=float(cols["cy"][0]),
            distortion=distortion,  # type: ignore[arg-type]
        )

    def read_depth_m(self, i: int) -> np.ndarray:
        """Depth of frame position ``i`` in metres, [H x W] float32, 0 where invalid."""
        import cv2

        raw = cv2.imread(self.depth_paths[i], cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise OSError(f"{self.depth_paths[i]}: cannot read depth image")
        return raw.astype(np.float32) / np.float32(self.depth_scale)

    def read_rgb(self, i: int) -> np.ndarray:
        """Colour of frame position ``i``, [H x W x 3] uint8 in RGB order."""
        import cv2

        bgr = cv2.imread(self.rgb_paths[i], cv2.IMREAD_COLOR)
        if bgr is None:
            raise OSError(f"{self.rgb_paths[i]}: cannot read image")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def image_root_and_names(self) -> tuple[Path, list[str]]:
        """The deepest folder holding every colour image, and the image names relative to it."""
        import os

        root = Path(os.path.commonpath([str(Path(p).parent) for p in self.rgb_paths]))
        return root, [Path(p).relative_to(root).as_posix() for p in self.rgb_paths]


def nan_poses(n: int) -> np.ndarray:
    """[n x 4 x 4] of NaN: no frame posed yet."""
    return np.full((n, 4, 4), np.nan)
