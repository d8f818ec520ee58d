"""Configuration of the synthetic sequence generator: scene, camera trajectory, sensor, and the whole.

All configs are frozen dataclasses of plain values, so a config serialises to JSON (``synth.json``),
compares by value, and ``dataclasses.replace`` derives variants (the difficulty families).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class SceneConfig:
    """The room and what is in it.

    texture_style: ``rich`` (varied natural textures), ``low`` (nearly uniform paint) or ``repetitive``
    (identical periodic cells). Counts are inclusive [min, max] ranges drawn per sequence.
    light_change: ``none``, ``dim`` (slow large brightness swings), ``switch`` (lights turning off/on)
    or ``both``; light_change_amount: the largest relative drop of a light (0..1).
    dark_fraction / specular_fraction: share of objects with very dark / glossy materials (dark surfaces
    return no depth, glossy highlights neither). ir_absorbing: share of every large surface covered
    by patches that return no depth.
    """

    room_size_m: tuple[float, float, float, float, float, float] = (4.0, 6.5, 3.5, 5.5, 2.5, 3.0)  # x, y, z ranges
    texture_style: str = "rich"
    wall_furniture: tuple[int, int] = (4, 7)
    centre_furniture: tuple[int, int] = (2, 4)
    small_objects: tuple[int, int] = (4, 8)
    posters: tuple[int, int] = (2, 5)
    rugs: tuple[int, int] = (0, 2)
    num_lights: int = 2
    light_intensity: float = 2.2
    ambient: float = 0.28
    shadows: bool = True
    light_change: str = "none"
    light_change_amount: float = 0.0
    dark_fraction: float = 0.1
    specular_fraction: float = 0.15
    ir_absorbing: float = 0.0


@dataclass(frozen=True)
class TrajectoryConfig:
    """A hand-held camera circling the room while looking across it (see ``camera_path``).

    speed_mps: target translation speed; turn_rate_dps: how fast the camera goes round the loop
    (the orbit radius is speed / turn rate, limited by the room); loops: if set, the turn rate is chosen
    so the sequence goes round this many times (revisiting places); wobble_m / look_wobble_m: slow
    smooth deviations of the position / the looked-at point; roll_deg: slow roll amplitude;
    shake_deg / shake_m / shake_hz: hand shake (fast small rotations / translations).
    """

    speed_mps: float = 0.25
    turn_rate_dps: float = 12.0
    loops: float | None = None
    height_m: float = 1.45
    wobble_m: float = 0.08
    look_wobble_m: float = 0.25
    roll_deg: float = 2.0
    speed_variation: float = 0.25
    shake_deg: float = 0.05
    shake_m: float = 0.0005
    shake_hz: float = 5.0


@dataclass(frozen=True)
class SensorConfig:
    """Depth and colour sensor models; ``SensorConfig.ideal()`` turns every imperfection off.

    Depth: sigma(z) = depth_noise_base_m + depth_noise_quadratic * z^2 (Kinect-like); disparity
    quantisation with steps of ``disparity_step_px`` for a stereo/structured-light sensor of baseline
    ``baseline_m`` and focal length ``sensor_focal_px`` (its own, independent of the output resolution;
    a step of 0 disables); missing depth beyond ``grazing_angle_deg`` from the surface normal,
    outside [min_range_m, max_range_m], on dark surfaces (albedo luminance below ``dark_albedo``), on
    specular highlights brighter than ``specular_dropout``, at depth discontinuities
    (``edge_dropout``) and at random pixels (``speckle_dropout``). The 16-bit PNG stores 1/5000 m.
    Colour: read noise and shot noise (linear units), auto exposure (``auto_exposure`` adaptation rate
    per frame, 0 fixes the exposure) with random drift ``exposure_jitter`` (log-gain std per second),
    motion blur over ``exposure_time_s`` of camera motion (0 disables).

    Real-sensor effects (all off by default, so older configs render byte-identically):
    ``depth_scale`` multiplies every measured depth (a depth-unit / baseline calibration error);
    ``depth_time_offset_s`` measures depth at frame time + offset while both files carry the frame's
    timestamp (unsynchronised colour and depth clocks); ``rolling_shutter_s`` is the colour readout time
    from the top row to the bottom row, row v seen at t + (v / (H - 1) - 0.5) * rolling_shutter_s (the
    middle row at the timestamp, where the ground-truth pose is); ``depth_distortion_radial_px`` and
    ``depth_distortion_field_px`` add a fixed per-sensor disparity bias (in sensor pixels, like
    structured-light sensors' residual lens / pattern distortion): radial (this value at the image corners,
    growing with r^2) plus a smooth low-frequency field of this standard deviation; a disparity bias
    becomes a depth error growing with z^2 (needs ``baseline_m`` > 0). ``covered_fraction`` (start, stop):
    the frames i with start <= i / num_frames < stop are taken with the lens covered (a hand over the
    camera): a dark, noisy colour image and no depth; the exposure state does not see them.
    """

    depth_noise_base_m: float = 0.0005
    depth_noise_quadratic: float = 0.0014
    disparity_step_px: float = 0.125
    baseline_m: float = 0.075
    sensor_focal_px: float = 580.0
    min_range_m: float = 0.3
    max_range_m: float = 6.0
    grazing_angle_deg: float = 78.0
    dark_albedo: float = 0.03
    specular_dropout: float = 0.5
    edge_dropout: bool = True
    speckle_dropout: float = 0.002
    color_read_noise: float = 0.004
    color_shot_noise: float = 0.01
    auto_exposure: float = 0.15
    exposure_jitter: float = 0.05
    exposure_time_s: float = 0.008
    # Depth camera offset from the colour camera that the dataset's registration ignores (rigs with
    # separate colour and depth cameras): translation in metres and rotation (x, y, z axis angles) in
    # degrees, applied as colour_from_depth. Depth is measured from the offset camera but stored on the
    # colour pixel grid as if both were one camera.
    depth_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    depth_offset_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    depth_scale: float = 1.0
    depth_time_offset_s: float = 0.0
    rolling_shutter_s: float = 0.0
    depth_distortion_radial_px: float = 0.0
    depth_distortion_field_px: float = 0.0
    covered_fraction: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        if not self.depth_scale > 0:
            raise ValueError(f"SensorConfig: depth_scale must be > 0, got {self.depth_scale}")
        if not self.rolling_shutter_s >= 0:
            raise ValueError(f"SensorConfig: rolling_shutter_s must be >= 0, got {self.rolling_shutter_s}")
        if abs(self.depth_time_offset_s) > 1.0:
            raise ValueError(f"SensorConfig: depth_time_offset_s must be within 1 s, got {self.depth_time_offset_s}")
        lo, hi = self.covered_fraction
        if not 0.0 <= lo <= hi <= 1.0:
            raise ValueError(f"SensorConfig: covered_fraction must satisfy 0 <= start <= stop <= 1, got {self.covered_fraction}")
        if self.depth_distortion_field_px < 0:
            raise ValueError(f"SensorConfig: depth_distortion_field_px must be >= 0, got {self.depth_distortion_field_px}")
        if (self.depth_distortion_radial_px or self.depth_distortion_field_px) and not (
                self.baseline_m > 0 and self.sensor_focal_px > 0):
            raise ValueError("SensorConfig: a depth distortion (disparity bias) needs baseline_m > 0 and sensor_focal_px > 0")

    def covered(self, frame: int, num_frames: int) -> bool:
        """Whether ``frame`` of a sequence of ``num_frames`` is taken with the lens covered."""
        lo, hi = self.covered_fraction
        return hi > lo and lo <= frame / num_frames < hi

    @property
    def has_distortion(self) -> bool:
        """Whether a fixed disparity bias field is applied to the depth."""
        return bool(self.depth_distortion_radial_px or self.depth_distortion_field_px)

    @classmethod
    def ideal(cls) -> "SensorConfig":
        """A perfect sensor: exact depth (up to the 1/5000 m PNG step), clean fixed-exposure colour."""
        return cls(
            depth_noise_base_m=0.0, depth_noise_quadratic=0.0, disparity_step_px=0.0, min_range_m=0.0,
            max_range_m=13.0, grazing_angle_deg=90.0, dark_albedo=0.0, specular_dropout=float("inf"),
            edge_dropout=False, speckle_dropout=0.0, color_read_noise=0.0, color_shot_noise=0.0,
            auto_exposure=0.0, exposure_jitter=0.0, exposure_time_s=0.0,
        )


@dataclass(frozen=True)
class SynthConfig:
    """One synthetic RGB-D sequence.

    focal_px: None gives 525 * width / 640 (a Kinect-like 62 degree horizontal field of view);
    the principal point is the image centre, cx = (width - 1) / 2 (ETH3D pixel-centre convention).
    start_time_s: timestamp of the first frame; frame i is at start + i / fps, rounded to 1 us.
    family: the difficulty family this config came from (informational, recorded in synth.json).
    """

    num_frames: int = 150
    width: int = 640
    height: int = 480
    fps: float = 30.0
    focal_px: float | None = None
    start_time_s: float = 1000.0
    family: str = "custom"
    scene: SceneConfig = field(default_factory=SceneConfig)
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)

    def __post_init__(self) -> None:
        if self.num_frames < 1:
            raise ValueError(f"num_frames must be >= 1, got {self.num_frames}")
        if self.width < 8 or self.height < 8:
            raise ValueError(f"resolution must be at least 8x8, got {self.width}x{self.height}")
        if not self.fps > 0:
            raise ValueError(f"fps must be > 0, got {self.fps}")
        if self.focal_px is not None and not self.focal_px > 0:
            raise ValueError(f"focal_px must be > 0, got {self.focal_px}")

    @property
    def intrinsics(self) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) in the ETH3D convention: pixel (0, 0) is the centre of the top-left pixel."""
        f = self.focal_px if self.focal_px is not None else 525.0 * self.width / 640.0
        return (float(f), float(f), (self.width - 1) / 2.0, (self.height - 1) / 2.0)


def config_to_dict(config: SynthConfig) -> dict[str, Any]:
    """Plain JSON-compatible dict of a config (tuples become lists, inf becomes a string)."""

    def clean(value: Any) -> Any:
        if isinstance(value, dict):
            return {k: clean(v) for k, v in value.items()}
        if isinstance(value, (list, tuple)):
            return [clean(v) for v in value]
        if isinstance(value, float) and value in (float("inf"), float("-inf")):
            return "inf" if value > 0 else "-inf"
        return value

    return clean(dataclasses.asdict(config))


def config_from_dict(data: dict[str, Any]) -> SynthConfig:
    """Inverse of ``config_to_dict``; unknown keys raise ``ValueError`` naming them."""

    def build(cls: type, values: dict[str, Any]) -> Any:  # missing keys take their defaults (older records)
        names = {f.name: f for f in dataclasses.fields(cls)}
        unknown = set(values) - set(names)
        if unknown:
            raise ValueError(f"unknown {cls.__name__} keys: {sorted(unknown)}")
        kwargs = {}
        for key, value in values.items():
            if key == "scene":
                value = build(SceneConfig, value)
            elif key == "trajectory":
                value = build(TrajectoryConfig, value)
            elif key == "sensor":
                value = build(SensorConfig, value)
            elif isinstance(value, list):
                value = tuple(value)
            elif value in ("inf", "-inf"):
                value = float(value)
            kwargs[key] = value
        return cls(**kwargs)

    return build(SynthConfig, data)
