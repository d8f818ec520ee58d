"""The difficulty suite: named families of configs, modelled on what makes ETH3D sequences fail.

``easy``: slow hand-held motion in a richly textured room. ``fast_motion``: quick turns, hand shake,
longer exposure (motion blur). ``low_texture``: nearly uniform paint everywhere. ``repetitive_texture``:
identical tiles, wallpaper and checkers. ``lighting_change``: lights dimming and switching with a lagging
auto exposure. ``depth_holes``: IR-absorbing patches, dark and glossy objects, short range, large
grazing loss. ``long_loop``: a long sequence going round the room twice (revisits). ``misregistered_depth``:
the depth camera sits a few millimetres and a fraction of a degree off the colour camera (the registration
ignores it) and depth noise grows twice as fast with distance: the bias of real RGB-D rigs.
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
)

DEFAULT_FRAMES = 150
LONG_LOOP_FRAMES = 900


def _family_parts(family: str) -> tuple[SceneConfig, TrajectoryConfig, SensorConfig, int]:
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
    elif family == "long_loop":
        traj = dataclasses.replace(traj, loops=2.0, speed_mps=0.3)
        frames = LONG_LOOP_FRAMES
    else:
        raise ValueError(f"unknown synth family {family!r}; expected one of {', '.join(FAMILIES)}")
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
