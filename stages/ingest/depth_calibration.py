"""Self-calibration of the colour-to-depth offset from single frames: depth edges should sit on colour edges.

A depth map stored on the colour grid by a wrong (or absent) registration shows its object outlines a few
pixels off the colour image's. That needs no camera motion to see, unlike the offset's effect on relative
poses (docs/refinement.md, "Self-calibration"). For a rigid ``colour_from_depth`` D:

- **Depth boundaries.** Where a valid depth pixel p has, along a row or column, a farther valid pixel q
  (10% + 5 cm) with at most three invalid pixels between them, the outline lies midway between p and q
  (sensors drop the mixed pixels on both sides of an edge). That point, lifted with p's depth, is a point of
  the outline in the depth camera.
- **Colour edges.** The colour image's gradient magnitude, Gaussian-smoothed, normalised by its 99th
  percentile and clipped at 1: a ridge along every colour edge.
- **Cost.** Each boundary point moved by D into the colour camera should land on a ridge: its residual is
  ``1 - ridge`` there. D (rotation vector, translation) minimises the sum of squares over frames spread over
  the sequence, coarse to fine (smoothing 2, 1, 0.7 pixels at a width of at most 320).

The estimate is applied (every stage then reads depth re-registered by it,
:func:`stages.common.depth_registration.register_depth`) only when it explains the edges clearly better than
the identity: the cost drops by ``min_gain`` and on three quarters of the frames, and the outlines move by
at least ``min_shift_px``. On the synthetic suite the drop is 45-52% where the depth is misregistered and
0-3% where it is not (10% on the TUM sample, whose lens distortion skips the estimate anyway).

Known limits: a rotation about x and a translation along y move outlines almost alike at one depth (so do y
and x), and the translation along the optical axis is seen only through the outlines' scale: the
estimate can trade them against each other while the outlines still land right. Lens distortion is not
modelled: sequences with distortion are not estimated.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import pyarrow as pa

from manifests.schemas import MATRIX4

from stages.common.depth_registration import lift, project
from stages.common.errors import InputError
from stages.common.rgbd import Camera, load_depth, load_grey
from stages.evaluate.metrics import rotation_angle

log = logging.getLogger("syncpose.ingest")

MAX_GAP_PX = 3  # invalid pixels between the two sides of an outline
EDGE_RELATIVE_JUMP = 0.1
EDGE_MIN_JUMP_M = 0.05
EDGE_NOISE = 0.5  # of an outline point's residual, 1 - ridge
POINTS_PER_INDEPENDENT = 10.0
BORDER_PX = 6  # outlines this close to the image border are left out (smoothing, and points leaving the image)


@dataclass(frozen=True)
class DepthCalibrationConfig:
    """Settings of the colour-to-depth offset estimate (module docstring).

    mode: "estimate" (the default) records the offset in the sequences manifest; "auto" also applies a clear one
    (docs/refinement.md, "The colour-depth offset from edges": it helps some misregistered sequences and
    hurts others); "off" skips it."""

    mode: str = "estimate"
    frames: int = 16  # spread over the sequence
    max_width: int = 320  # images are subsampled to at most this width for the estimate
    sigmas_px: tuple[float, ...] = (2.0, 1.0, 0.7)  # coarse to fine, at the subsampled width
    min_gain: float = 0.25  # relative drop of the edge cost from the identity to the estimate
    min_share_better: float = 0.75  # of the frames
    min_shift_px: float = 0.5  # mean movement of the outlines, full-resolution pixels
    prior_deg: float = 1.0  # the offset's prior sigmas (rotation per axis, translation per axis)
    prior_m: float = 0.02
    max_evaluations: int = 80  # of the cost per smoothing level (the cost is piecewise bilinear: no tight optimum)

    def __post_init__(self) -> None:
        if self.mode not in ("auto", "estimate", "off"):
            raise ValueError(f"depth_calibration.mode must be 'auto', 'estimate' or 'off', got {self.mode!r}")
        if self.frames < 1 or self.max_width < 16 or not self.sigmas_px or min(self.sigmas_px) <= 0:
            raise ValueError("depth_calibration needs frames >= 1, max_width >= 16 and positive sigmas_px")


@dataclass
class DepthCalibration:
    """What the estimate found. colour_from_depth: [4 x 4] (a depth-camera point d is at R d + t in the colour
    camera); costs: mean squared edge residual at the identity and at the estimate; applied: whether the
    depth is re-registered with it; reason: why (or why not)."""

    colour_from_depth: np.ndarray = field(default_factory=lambda: np.eye(4))
    cost_identity: float = float("nan")
    cost_estimate: float = float("nan")
    share_better: float = 0.0
    shift_px: float = 0.0
    frames_used: int = 0
    points: int = 0
    applied: bool = False
    reason: str = ""

    @property
    def gain(self) -> float:
        """Relative drop of the edge cost (0 when not estimated)."""
        if not (self.cost_identity > 0 and np.isfinite(self.cost_estimate)):
            return 0.0
        return 1.0 - self.cost_estimate / self.cost_identity

    def offset_m(self) -> float:
        return float(np.linalg.norm(self.colour_from_depth[:3, 3]))

    def offset_deg(self) -> float:
        return float(np.degrees(rotation_angle(self.colour_from_depth[None, :3, :3])[0]))


def depth_outline_points(depth: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Points on the outlines of nearer surfaces, in the depth camera (module docstring).

    depth: [H x W] metres (0 = invalid); k: [3 x 3] -> [P x 3]"""
    h, w = depth.shape
    valid = depth > 0
    inner = np.zeros_like(valid)
    inner[BORDER_PX:h - BORDER_PX, BORDER_PX:w - BORDER_PX] = True
    out = []
    for dy, dx in ((0, 1), (1, 0), (0, -1), (-1, 0)):
        open_gap = np.ones_like(valid)  # only invalid pixels seen so far between p and p + step * d
        for step in range(1, MAX_GAP_PX + 2):
            far = np.roll(depth, (-step * dy, -step * dx), axis=(0, 1))
            far_valid = np.roll(valid, (-step * dy, -step * dx), axis=(0, 1))
            edge = valid & inner & far_valid & open_gap & (far > depth * (1 + EDGE_RELATIVE_JUMP) + EDGE_MIN_JUMP_M)
            rows, cols = np.nonzero(edge)
            out.append(lift(k, cols + 0.5 * step * dx, rows + 0.5 * step * dy, depth[rows, cols].astype(np.float64)))
            open_gap &= ~far_valid
    return np.concatenate(out) if out else np.zeros((0, 3))


def colour_ridges(grey: np.ndarray, sigma_px: float, step: int) -> np.ndarray:
    """The normalised, clipped gradient magnitude of a grey image smoothed by ``sigma_px`` (at the subsampled
    resolution), subsampled by ``step``. grey: [H x W] uint8 -> [ceil(H/step) x ceil(W/step)] in [0, 1]"""
    smooth = cv2.GaussianBlur(grey.astype(np.float32) / 255.0, (0, 0), sigma_px * step)[::step, ::step]
    magnitude = np.hypot(cv2.Sobel(smooth, cv2.CV_32F, 1, 0), cv2.Sobel(smooth, cv2.CV_32F, 0, 1)).astype(np.float64)
    return np.clip(magnitude / max(float(np.percentile(magnitude, 99)), 1e-9), 0.0, 1.0)


def _bilinear(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    h, w = image.shape
    x, y = np.clip(x, 0, w - 1.001), np.clip(y, 0, h - 1.001)
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    ax, ay = x - x0, y - y0
    return (image[y0, x0] * (1 - ax) * (1 - ay) + image[y0, x0 + 1] * ax * (1 - ay)
            + image[y0 + 1, x0] * (1 - ax) * ay + image[y0 + 1, x0 + 1] * ax * ay)


def _transform(params: np.ndarray) -> np.ndarray:
    """[6] (rotation vector, translation) -> [4 x 4]."""
    out = np.eye(4)
    out[:3, :3] = cv2.Rodrigues(np.asarray(params[:3], dtype=np.float64))[0]
    out[:3, 3] = params[3:]
    return out


def _project(points: np.ndarray, k: np.ndarray, transform: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Depth-camera points [P x 3] moved by ``transform`` [4 x 4] into the colour camera -> pixel (x, y)."""
    return project(k, points @ transform[:3, :3].T + transform[:3, 3])


def estimate_offset(views: list[tuple[np.ndarray, np.ndarray]], k: np.ndarray, step: int,
                    config: DepthCalibrationConfig = DepthCalibrationConfig()) -> DepthCalibration:
    """The colour_from_depth offset that puts the depth outlines on the colour edges (module docstring).

    views: per frame (grey [H x W] uint8, depth [H x W] metres) at full resolution; k: [3 x 3] full-resolution
    pinhole intrinsics; step: subsampling of both for the estimate. Returns the estimate with its decision."""
    from scipy.optimize import least_squares

    ks = k.copy()
    ks[:2] /= step  # sampling every step-th pixel from pixel 0 keeps the pixel-centre convention
    frames = []
    for grey, depth in views:
        points = depth_outline_points(np.asarray(depth)[::step, ::step], ks)
        if len(points):
            frames.append((points, [colour_ridges(grey, s, step) for s in config.sigmas_px]))
    result = DepthCalibration(frames_used=len(frames), points=sum(len(p) for p, _ in frames))
    if result.points < 100:
        result.reason = f"too few depth outlines ({result.points} points in {len(views)} frames)"
        return result

    # Data residuals in units of their noise, counted as one per POINTS_PER_INDEPENDENT neighbouring points (they
    # see the same edge), and the prior on the offset: it holds what the edges cannot tell apart.
    data_scale = 1.0 / (EDGE_NOISE * np.sqrt(POINTS_PER_INDEPENDENT))
    prior_scale = 1.0 / np.array([np.radians(config.prior_deg)] * 3 + [config.prior_m] * 3)

    def residuals(params: np.ndarray, level: int) -> np.ndarray:
        transform = _transform(params)
        parts = []
        for points, ridges in frames:
            x, y = _project(points, ks, transform)
            parts.append(data_scale * (1.0 - _bilinear(ridges[level], x, y)))
        parts.append(prior_scale * params)
        return np.concatenate(parts)

    params = np.zeros(6)
    for level in range(len(config.sigmas_px)):
        params = least_squares(residuals, params, args=(level,), diff_step=1e-3, x_scale=0.01, ftol=1e-4, xtol=1e-4,
                               max_nfev=config.max_evaluations).x
    finest = len(config.sigmas_px) - 1
    transform = _transform(params)
    per_frame = np.array([[np.mean((1.0 - _bilinear(r[finest], *_project(p, ks, t))) ** 2) for t in (np.eye(4), transform)]
                          for p, r in frames])
    result.colour_from_depth = transform
    result.cost_identity, result.cost_estimate = (float(v) for v in per_frame.mean(axis=0))
    result.share_better = float(np.mean(per_frame[:, 1] < per_frame[:, 0]))
    shifts = [np.hypot(*(np.subtract(_project(p, ks, transform), _project(p, ks, np.eye(4))))) for p, _ in frames]
    result.shift_px = float(np.mean(np.concatenate(shifts))) * step
    return _decide(result, config)


def _decide(result: DepthCalibration, config: DepthCalibrationConfig) -> DepthCalibration:
    clear = (result.gain >= config.min_gain and result.share_better >= config.min_share_better
             and result.shift_px >= config.min_shift_px)
    summary = (f"edge cost {result.cost_identity:.4f} -> {result.cost_estimate:.4f} ({100 * result.gain:.0f}% lower, "
               f"better on {100 * result.share_better:.0f}% of {result.frames_used} frames), outlines moved "
               f"{result.shift_px:.2f} px")
    if not clear:
        result.reason = f"not applied: {summary}; needs {100 * config.min_gain:.0f}% lower on " \
                        f"{100 * config.min_share_better:.0f}% of frames and {config.min_shift_px:.2f} px"
    elif config.mode != "auto":
        result.reason = f"recorded, not applied (mode {config.mode}): {summary}"
    else:
        result.applied = True
        result.reason = f"applied: {summary}"
    return result


def calibrate_sequence(frames: list[dict[str, Any]], config: DepthCalibrationConfig = DepthCalibrationConfig()
                       ) -> DepthCalibration | None:
    """The offset of one sequence from ``config.frames`` frames spread over it (rows of its frames manifest).

    None when the mode is "off". Lens distortion or frames that cannot be read give an estimate that is not
    applied, with the reason."""
    if config.mode == "off" or not frames:
        return None
    camera = Camera.from_row(frames[0])
    if camera.distortion is not None:
        return DepthCalibration(reason="not estimated: the colour camera has lens distortion (not modelled)")
    chosen = np.unique(np.linspace(0, len(frames) - 1, min(config.frames, len(frames))).round().astype(int))
    views = []
    for i in chosen:
        try:
            views.append((load_grey(frames[i]), load_depth(frames[i])))
        except InputError as exc:  # a frame that cannot be read only leaves the estimate
            log.warning("%s: frame %d left out of the depth offset estimate: %s", frames[i]["sequence"], i, exc)
    if not views:
        return DepthCalibration(reason="not estimated: no frame could be read")
    step = max(1, math.ceil(camera.width / config.max_width))
    return estimate_offset(views, camera.matrix, step, config)


def with_depth_calibration(frames: pa.Table, sequence: dict[str, Any], config: DepthCalibrationConfig
                           ) -> tuple[pa.Table, dict[str, Any]]:
    """Estimate one sequence's offset and record it: the frames table (pyarrow) gains ``colour_from_depth``
    where it is applied, the sequences row ``depth_offset_*`` and ``depth_registration`` (why)."""

    try:
        calib = calibrate_sequence(frames.to_pylist(), config)
    except (ValueError, FloatingPointError, np.linalg.LinAlgError) as exc:  # an optional estimate: never fail ingest
        log.warning("%s: depth offset not estimated: %s", sequence["name"], exc)
        calib = DepthCalibration(reason=f"not estimated: {exc}")
    sequence = dict(sequence)
    if calib is None:
        return frames, sequence
    estimated = np.isfinite(calib.cost_estimate)
    matrix = [float(v) for v in calib.colour_from_depth.ravel()]
    sequence.update(depth_offset_estimate=matrix if estimated else None,
                    depth_offset_m=calib.offset_m() if estimated else None,
                    depth_offset_deg=calib.offset_deg() if estimated else None,
                    depth_registration=calib.reason)
    if estimated:
        log.info("%s: depth offset estimate %.1f mm / %.2f deg, %s", sequence["name"], 1000 * calib.offset_m(),
                 calib.offset_deg(), calib.reason)
    else:
        log.info("%s: depth offset %s", sequence["name"], calib.reason)
    if calib.applied:
        column = pa.array([matrix] * frames.num_rows, type=MATRIX4)
        index = frames.schema.get_field_index("colour_from_depth")
        frames = frames.set_column(index, frames.schema.field(index), column)
    return frames, sequence
