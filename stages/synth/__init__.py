"""Synthetic indoor RGB-D sequences with exact ground truth, in the ETH3D SLAM layout.

Rooms with furniture-like shapes and procedural textures, ray cast with Open3D on CPU, a hand-held
camera loop, and depth/colour sensor models; a difficulty suite of families modelled on what makes
ETH3D sequences fail; and the small embedded demo dataset.
"""

from .config import SceneConfig, SensorConfig, SynthConfig, TrajectoryConfig, config_from_dict, config_to_dict
from .families import BASE_FAMILIES, FAMILIES, REAL_LIKE, family_config, is_family, real_like
from .writer import (
    DATASET_LIST,
    DEMO_SEQUENCES,
    SYNTH_VERSION,
    SynthOutputError,
    demo_configs,
    frame_timestamps,
    prepare_sequence,
    read_sensor_truth,
    sensor_truth,
    write_demo,
    write_sequence,
    write_sequences,
    write_suite,
)

__all__ = [
    "BASE_FAMILIES",
    "DATASET_LIST",
    "DEMO_SEQUENCES",
    "FAMILIES",
    "REAL_LIKE",
    "SYNTH_VERSION",
    "SceneConfig",
    "SensorConfig",
    "SynthConfig",
    "SynthOutputError",
    "TrajectoryConfig",
    "config_from_dict",
    "config_to_dict",
    "demo_configs",
    "family_config",
    "is_family",
    "real_like",
    "read_sensor_truth",
    "sensor_truth",
    "frame_timestamps",
    "prepare_sequence",
    "write_demo",
    "write_sequence",
    "write_sequences",
    "write_suite",
]
