"""The difficulty suite: named families of configs, modelled on what makes ETH3D sequences fail.

``easy``: slow hand-held motion in a richly textured room. ``fast_motion``: quick turns, hand shake,
longer exposure (motion blur). ``low_texture``: nearly uniform paint everywhere. ``repetitive_texture``:
identical tiles, wallpaper and checkers. ``lighting_change``: lights dimming and switching with a lagging
auto exposure. ``depth_holes``: IR-absorbing patches, dark and glossy objects, short range, large
grazing loss. ``long_loop``: a long sequence going round the room twice (revisits). ``misregistered_depth``:
the depth camera sits a few millimetres and a fraction of a degree off the colour camera (the registration
ignores it) and depth noise grows twice as fast with distance: the bias of real RGB-D rigs.
``misregistered_depth_large``: the same with a centimetre-sized offset (2.9 cm, 1.0 deg), the size a
self-calibration must recover. ``time_offset_depth_scale``: depth measured 25 ms after the colour image
(both files carry the colour timestamp) and 3 % short (depth scale 0.97). ``covered_gap``: the easy path with the lens covered for the middle tenth of
the sequence (15 of 150 frames, 4 of 40): nothing registers across the gap, so the pose graph falls
into two components that the sync stage must place next to each other.

``real_<family>`` (any family above, e.g. ``real_easy``) is that family seen by a realistic structured-light
RGB-D sensor (``REAL_LIKE``): a fixed radial + low-frequency disparity bias (centimetres at the image
corners at 3 m), a 1 % depth scale error, depth 10 ms after colour, a 25 ms rolling shutter on the colour
camera, stronger depth and colour noise and a livelier auto exposure. The true values of every sequence
are in its synth.json (``sensor_truth``; ``writer.read_sensor_truth``).
"""

from __future__ import annotations

import dataclasses

from .config import SceneConfig, SensorConfig, SynthConfig, TrajectoryConfig

FAMILIES: tuple[str, ...] = (
    "easy",
    "fast_motion",
    "low_texture",
    "repetitive_texture",
    "lighting_change",
    "depth_holes",
    "long_loop",
    "misregistered_depth",
    "misregistered_depth_large",
    "time_offset_depth_scale",
    "covered_gap",
    "real_easy",
    "real_fast_motion",
    "real_low_texture",
)
BASE_FAMILIES: tuple[str, ...] = tuple(f for f in FAMILIES if not f.startswith("real_"))
REAL_PREFIX = "real_"

# A realistic structured-light sensor (Kinect v1 / Xtion class; see docs/synthetic-real-like.md for the
# magnitudes). Applied on top of a family's own sensor settings.
REAL_LIKE: dict[str, float] = {
    "depth_noise_base_m": 0.001,
    "depth_noise_quadratic": 0.0020,
    "disparity_step_px": 0.125,
    "depth_distortion_radial_px": 0.08,
    "depth_distortion_field_px": 0.04,
    "depth_scale": 1.01,
    "depth_time_offset_s": 0.010,
    "rolling_shutter_s": 0.025,
    "color_read_noise": 0.006,
    "color_shot_noise": 0.015,
    "auto_exposure": 0.25,
    "exposure_jitter": 0.08,
}


def real_like(sensor: SensorConfig) -> SensorConfig:
    """``sensor`` with the realistic sensor profile ``REAL_LIKE`` (larger noise values of the family kept)."""
    values = dict(REAL_LIKE)
    for key in ("depth_noise_base_m", "depth_noise_quadratic", "exposure_jitter"):
        values[key] = max(values[key], getattr(sensor, key))
    return dataclasses.replace(sensor, **values)


def is_family(name: str) -> bool:
    """Whether ``family_config`` knows ``name`` (a suite family, or ``real_`` + a base family)."""
    return name in FAMILIES or (name.startswith(REAL_PREFIX) and name[len(REAL_PREFIX):] in BASE_FAMILIES)

DEFAULT_FRAMES = 150
LONG_LOOP_FRAMES = 900


def _family_parts(family: str) -> tuple[SceneConfig, TrajectoryConfig, SensorConfig, int]:
    if family.startswith(REAL_PREFIX) and family[len(REAL_PREFIX):] in BASE_FAMILIES:
        scene, traj, sensor, frames = _family_parts(family[len(REAL_PREFIX):])
        return scene, traj, real_like(sensor), frames
    scene, traj, sensor = SceneConfig(), TrajectoryConfig(), SensorConfig()
    frames = DEFAULT_FRAMES
    if family == "easy":
        traj = dataclasses.replace(traj, speed_mps=0.2, turn_rate_dps=10.0)
    elif family == "fast_motion":
        traj = dataclasses.replace(traj, speed_mps=0.8, turn_rate_dps=45.0, wobble_m=0.12, look_wobble_m=0.4,
                                   roll_deg=5.0, speed_variation=0.4, shake_deg=1.2, shake_m=0.006, shake_hz=6.0)
        sensor = dataclasses.replace(sensor, exposure_time_s=0.02)
    elif family == "low_texture":
        scene = dataclasses.replace(scene, texture_style="low", posters=(0, 1), small_objects=(1, 3), rugs=(0, 0))
    elif family == "repetitive_texture":
        scene = dataclasses.replace(scene, texture_style="repetitive", posters=(2, 4), rugs=(1, 2))
    elif family == "lighting_change":
        scene = dataclasses.replace(scene, num_lights=3, light_change="both", light_change_amount=0.85)
        sensor = dataclasses.replace(sensor, auto_exposure=0.05, exposure_jitter=0.25)
    elif family == "depth_holes":
        scene = dataclasses.replace(scene, ir_absorbing=0.25, dark_fraction=0.35, specular_fraction=0.35)
        sensor = dataclasses.replace(sensor, max_range_m=4.0, grazing_angle_deg=65.0, speckle_dropout=0.03,
                                     specular_dropout=0.25, dark_albedo=0.06)
    elif family == "misregistered_depth":
        sensor = dataclasses.replace(sensor, depth_offset_m=(0.012, -0.006, 0.004), depth_offset_deg=(0.4, -0.3, 0.5),
                                     depth_noise_quadratic=0.0028)
    elif family == "misregistered_depth_large":
        sensor = dataclasses.replace(sensor, depth_offset_m=(0.025, -0.012, 0.008), depth_offset_deg=(0.6, -0.5, 0.6),
                                     depth_noise_quadratic=0.0028)
    elif family == "time_offset_depth_scale":
        traj = dataclasses.replace(traj, speed_mps=0.35, turn_rate_dps=18.0)
        sensor = dataclasses.replace(sensor, depth_time_offset_s=0.025, depth_scale=0.97)
    elif family == "covered_gap":
        traj = dataclasses.replace(traj, speed_mps=0.2, turn_rate_dps=10.0)
        sensor = dataclasses.replace(sensor, covered_fraction=(0.45, 0.55))
    elif family == "long_loop":
        traj = dataclasses.replace(traj, loops=2.0, speed_mps=0.3)
        frames = LONG_LOOP_FRAMES
    else:
        raise ValueError(f"unknown synth family {family!r}; expected one of {', '.join(FAMILIES)} "
                         f"(or {REAL_PREFIX}<family> for any of {', '.join(BASE_FAMILIES)})")
    return scene, traj, sensor, frames


def family_config(
    family: str,
    *,
    num_frames: int | None = None,
    width: int | None = None,
    height: int | None = None,
    fps: float | None = None,
) -> SynthConfig:
    """The config of a difficulty family, with optional overrides (None keeps the family default:
    150 frames (long_loop 900), 640x480, 30 fps)."""
    scene, traj, sensor, frames = _family_parts(family)
    base = SynthConfig()
    return SynthConfig(
        num_frames=int(num_frames) if num_frames is not None else frames,
        width=int(width) if width is not None else base.width,
        height=int(height) if height is not None else base.height,
        fps=float(fps) if fps is not None else base.fps,
        family=family,
        scene=scene,
        trajectory=traj,
        sensor=sensor,
    )
