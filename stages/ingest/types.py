"""Configuration and result types of the ingest stage."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import pyarrow as pa

from .depth_calibration import DepthCalibrationConfig

#: Dataset kinds ingest understands. ``eth3d``, ``folder`` (a user's own data) and ``demo`` (the
#: synthetic renderer) use the ETH3D-layout reader; ``tum`` uses the TUM RGB-D reader.
DATASET_KINDS = ("eth3d", "folder", "demo", "tum")
ETH3D_LAYOUT_KINDS = ("eth3d", "folder", "demo")

Split = Literal["train", "test", "unknown"]
ImageCheck = Literal["header", "decode", "none"]


@dataclass(frozen=True)
class SequenceRef:
    """One sequence folder found by :func:`discover_sequences`.

    ``split`` is ``"train"`` (ground truth public), ``"test"`` (withheld) or ``"unknown"``.
    """

    name: str
    path: Path
    split: str


@dataclass
class IngestConfig:
    """Settings of the ingest stage.

    Attributes:
        depth_scale: depth PNG value per metre (ETH3D and TUM: 5000).
        max_association_dt: largest |t_rgb - t_depth| in seconds for a TUM rgb/depth pair.
        gt_max_gap: ground truth is dropped at a frame whose bracketing samples are further apart (s).
        verify_images: ``"header"`` reads PNG headers only (fast; other formats are decoded),
            ``"decode"`` decodes every image with OpenCV, ``"none"`` checks only that files exist
            (sizes then come from the first frame, decoded).
        depth_calibration: the colour-to-depth offset estimated from each sequence's edges, and applied to
            its depth where clear (:mod:`stages.ingest.depth_calibration`).
        intrinsics: explicit ``(fx, fy, cx, cy)`` (ETH3D pixel convention) overriding calibration.txt
            and the TUM camera table; never a silent default.
    """

    depth_scale: float = 5000.0
    max_association_dt: float = 0.02
    gt_max_gap: float = 1.0 / 75.0
    verify_images: str = "header"
    intrinsics: tuple[float, float, float, float] | None = None
    depth_calibration: DepthCalibrationConfig = field(default_factory=DepthCalibrationConfig)

    def __post_init__(self) -> None:
        if self.verify_images not in ("header", "decode", "none"):
            raise ValueError(f"IngestConfig.verify_images must be 'header', 'decode' or 'none', got {self.verify_images!r}")
        if not self.depth_scale > 0:
            raise ValueError(f"IngestConfig.depth_scale must be positive, got {self.depth_scale}")
        if not self.max_association_dt > 0:
            raise ValueError(f"IngestConfig.max_association_dt must be positive, got {self.max_association_dt}")
        if self.intrinsics is not None:
            if len(self.intrinsics) != 4:
                raise ValueError(f"IngestConfig.intrinsics must be (fx, fy, cx, cy), got {self.intrinsics!r}")
            fx, fy, _, _ = (float(v) for v in self.intrinsics)
            if not (fx > 0 and fy > 0):
                raise ValueError(f"IngestConfig.intrinsics: focal lengths must be positive, got {self.intrinsics!r}")
            self.intrinsics = tuple(float(v) for v in self.intrinsics)  # type: ignore[assignment]


@dataclass
class IngestedSequence:
    """The result of ingesting one sequence.

    ``sequence`` is one row of the ``sequences`` manifest (status ``"ok"``); ``frames`` is a table of
    the ``frames`` manifest schema, one row per associated rgb/depth pair in time order.
    """

    sequence: dict[str, Any]
    frames: pa.Table
    warnings: list[str] = field(default_factory=list)
