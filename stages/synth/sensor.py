"""Sensor models: a depth camera (noise, quantisation, missing data) and a colour camera (exposure,
motion blur, noise, sRGB 8-bit), both applied to a ``RenderedFrame``.

Every random draw comes from the ``rng`` passed in (seeded per frame by the writer), so a sequence is
reproducible frame by frame.
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np

from .config import SensorConfig
from .render import RenderedFrame
from .textures import linear_to_srgb

DEPTH_UNITS_PER_M = 5000.0
EDGE_RELATIVE_JUMP = 0.04  # a neighbour this much (relative) nearer/farther marks a depth edge...
EDGE_SLOPE_PX = 8.0  # ...and more than a plane at ~83 degrees changes per pixel (8 / focal), at any resolution
TARGET_LUMINANCE = 0.18  # auto exposure aims the mean linear luminance here
_LUMA = np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)


def depth_to_png_units(depth_m: np.ndarray) -> np.ndarray:
    """[H x W] metres (0 = invalid) -> uint16 in 1/5000 m, 0 where invalid or beyond the 16-bit range."""
    units = np.rint(np.asarray(depth_m, dtype=np.float64) * DEPTH_UNITS_PER_M)
    units[(units <= 0) | (units > 65535) | ~np.isfinite(units)] = 0
    return units.astype(np.uint16)


def disparity_bias(config: SensorConfig, width: int, height: int, rng: np.random.Generator) -> np.ndarray | None:
    """The sensor's fixed disparity bias [H x W] float64 in sensor pixels, or None without distortion.

    radial: ``depth_distortion_radial_px`` * r^2 with r = 1 at the image corners; field: a sum of eight
    plane waves of at most 1.5 cycles per image side with random directions and phases (drawn from
    ``rng``, once per sequence), scaled to a standard deviation of ``depth_distortion_field_px``.
    """
    if not config.has_distortion:
        return None
    u, v = np.meshgrid((np.arange(width) + 0.5) / width - 0.5, (np.arange(height) + 0.5) / height - 0.5)
    bias = config.depth_distortion_radial_px * (u * u + v * v) / 0.5
    if config.depth_distortion_field_px > 0:
        field = np.zeros_like(u)
        for _ in range(8):
            kx, ky = rng.uniform(-1.5, 1.5, size=2)
            field += np.cos(2 * np.pi * (kx * u + ky * v) + rng.uniform(0, 2 * np.pi))
        field -= field.mean()
        bias = bias + field * (config.depth_distortion_field_px / max(float(field.std()), 1e-12))
    return bias


def depth_sensor(frame: RenderedFrame, config: SensorConfig, focal_px: float, rng: np.random.Generator,
                 bias_px: np.ndarray | None = None) -> np.ndarray:
    """Measured depth [H x W] float32 metres (0 = missing) from the true z-depth of ``frame``.

    ``focal_px`` is the output image's focal length (it scales the depth-edge test with resolution);
    ``bias_px`` [H x W] the sensor's fixed disparity bias (``disparity_bias``): depth fb / (fb / z + bias),
    an error growing with z^2. ``depth_scale`` multiplies the result (after quantisation, like a wrong
    depth unit or baseline).
    """
    z = frame.depth.astype(np.float64)
    valid = z > 0
    if bias_px is not None:
        fb = config.sensor_focal_px * config.baseline_m
        disparity = np.where(valid, fb / np.maximum(z, 1e-6) + bias_px, 0.0)
        z = np.where(disparity > 1e-6, fb / np.maximum(disparity, 1e-6), 0.0)
        valid = z > 0
    sigma = config.depth_noise_base_m + config.depth_noise_quadratic * z * z
    if np.any(sigma > 0):
        z = z + rng.standard_normal(z.shape) * sigma
    if config.disparity_step_px > 0 and config.baseline_m > 0:
        fb = config.sensor_focal_px * config.baseline_m
        disparity = np.where(z > 0, fb / np.maximum(z, 1e-6), 0.0)
        disparity = np.round(disparity / config.disparity_step_px) * config.disparity_step_px
        z = np.where(disparity > 0, fb / np.maximum(disparity, 1e-9), 0.0)
    if config.depth_scale != 1.0:
        z = z * config.depth_scale
    missing = ~valid | (z < config.min_range_m) | (z > config.max_range_m)
    if config.grazing_angle_deg < 90:
        # Certain loss beyond the angle, a probabilistic ramp over the 10 degrees before it.
        angle = np.degrees(np.arccos(np.clip(frame.cos_incidence, 0.0, 1.0)))
        p_loss = np.clip((angle - (config.grazing_angle_deg - 10.0)) / 10.0, 0.0, 1.0)
        missing |= rng.uniform(size=z.shape) < p_loss
    if config.dark_albedo > 0:
        missing |= (frame.albedo @ _LUMA) < config.dark_albedo
    if np.isfinite(config.specular_dropout):
        missing |= frame.highlight > config.specular_dropout
    missing |= frame.absorbing
    if config.edge_dropout:
        missing |= _depth_edges(frame.depth, max(EDGE_RELATIVE_JUMP, EDGE_SLOPE_PX / focal_px))
    if config.speckle_dropout > 0:
        missing |= rng.uniform(size=z.shape) < config.speckle_dropout
    return np.where(missing, 0.0, z).astype(np.float32)


def _depth_edges(depth: np.ndarray, relative_jump: float) -> np.ndarray:
    """[H x W] bool: pixels next to a depth discontinuity (structured-light shadows / mixed pixels): the
    3x3 neighbourhood spans more than ``relative_jump`` times the nearest depth."""
    d = depth.astype(np.float32)
    big = np.float32(1e6)
    d = np.where(d > 0, d, big)
    lo = cv2.erode(d, np.ones((3, 3), np.uint8))
    hi = cv2.dilate(np.where(d < big, d, 0).astype(np.float32), np.ones((3, 3), np.uint8))
    return (hi - lo) > relative_jump * np.maximum(lo, 1e-3)


class ColorCamera:
    """A colour camera with state (its exposure) across the frames of one sequence.

    Args:
        frame_interval_s: 1 / fps (for the exposure drift rate).
    """

    def __init__(self, config: SensorConfig, frame_interval_s: float) -> None:
        self.config = config
        self.dt = frame_interval_s
        self.log_gain: float | None = None
        self.drift = 0.0

    def expose(self, radiance: np.ndarray, rng: np.random.Generator) -> float:
        """Update and return the exposure gain for a frame of linear ``radiance`` [H x W x 3]."""
        mean = float(np.mean(radiance @ _LUMA)) + 1e-6
        target = float(np.log(TARGET_LUMINANCE / mean))
        if self.log_gain is None:
            self.log_gain = target  # metered on the first frame
        else:
            a = self.config.auto_exposure
            self.log_gain = (1 - a) * self.log_gain + a * target
        if self.config.exposure_jitter > 0:
            # Mean-reverting random drift (Ornstein-Uhlenbeck, 1 s time constant) in log gain.
            self.drift += -self.drift * min(self.dt, 1.0) + self.config.exposure_jitter * np.sqrt(self.dt) * float(rng.standard_normal())
        return float(np.exp(self.log_gain + self.drift))

    def capture(
        self,
        frame: RenderedFrame,
        rng: np.random.Generator,
        project_at: Callable[[np.ndarray, float], np.ndarray] | None = None,
    ) -> np.ndarray:
        """8-bit sRGB image [H x W x 3] (RGB order) of a rendered frame.

        Args:
            project_at: (world points [N x 3], time offset s) -> pixel coordinates [N x 2] of those points
                in the camera at that offset from the frame time; enables motion blur when given.
        """
        cfg = self.config
        radiance = frame.radiance
        if project_at is not None and cfg.exposure_time_s > 0:
            radiance = _motion_blur(frame, radiance, cfg.exposure_time_s, project_at, cfg.rolling_shutter_s > 0)
        image = radiance * np.float32(self.expose(frame.radiance, rng))
        if cfg.color_read_noise > 0 or cfg.color_shot_noise > 0:
            sigma = np.sqrt(cfg.color_read_noise**2 + cfg.color_shot_noise**2 * np.clip(image, 0.0, None))
            image = image + sigma * rng.standard_normal(image.shape, dtype=np.float32)
        return np.rint(linear_to_srgb(image) * 255.0).astype(np.uint8)


def _motion_blur(frame: RenderedFrame, radiance: np.ndarray, exposure_s: float,
                 project_at: Callable[[np.ndarray, float], np.ndarray], rolling_shutter: bool = False) -> np.ndarray:
    """Average the image along each pixel's motion during the exposure (centred on the frame time).

    The colour seen at pixel x at offset tau is approximated by the colour at x - flow_tau(x) at the frame
    time, where flow_tau is the displacement of the surface point seen at x (ignores disocclusions).

    In a rolling-shutter frame each row saw its points at its own time, so they do not project onto their
    pixels under the frame time's pose: the flow is then measured from where they project at tau = 0 (the
    motion during the exposure, to first order the same for every row). Measured from the pixel grid, as before
    generator version 2, it also held the rows' displacement and the blur moved every row back to the frame
    time: the written image had no rolling shutter left wherever the blur spanned a pixel or more.
    """
    H, W = frame.depth.shape
    valid = (frame.depth > 0).reshape(-1)
    pts = frame.points.reshape(-1, 3)
    u, v = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    grid = np.stack([u.reshape(-1), v.reshape(-1)], 1)
    base = project_at(pts, 0.0).astype(np.float32) if rolling_shutter else grid
    ends = []
    for tau in (-exposure_s / 2, exposure_s / 2):
        uv = project_at(pts, tau).astype(np.float32)
        flow = np.where(valid[:, None], uv - base, 0.0)
        ends.append(flow)
    span = float(np.max(np.linalg.norm(ends[1] - ends[0], axis=1))) if valid.any() else 0.0
    samples = int(np.clip(np.ceil(span), 1, 15))
    if samples <= 1:
        return radiance
    out = np.zeros_like(radiance)
    for s in range(samples):
        alpha = s / (samples - 1)
        flow = (1 - alpha) * ends[0] + alpha * ends[1]
        map_xy = (grid - flow).reshape(H, W, 2)
        out += cv2.remap(radiance, map_xy[..., 0], map_xy[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out / np.float32(samples)
