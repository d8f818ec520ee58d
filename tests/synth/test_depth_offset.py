"""The depth camera offset of the misregistered_depth family, and records written before the setting existed."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from stages.synth import family_config, write_sequence
from stages.synth.writer import MARKER, _record, _same_record, colour_from_depth


def test_offset_depth_is_measured_from_another_camera(tmp_path: Path) -> None:
    base = family_config("easy", num_frames=2, width=160, height=120)
    shifted = family_config("misregistered_depth", num_frames=2, width=160, height=120)
    assert colour_from_depth(base) is None
    offset = colour_from_depth(shifted)
    assert offset is not None and 0.01 < np.linalg.norm(offset[:3, 3]) < 0.02
    a = write_sequence(tmp_path / "a", base, 3)
    b = write_sequence(tmp_path / "b", base.__class__(**{**base.__dict__, "sensor": shifted.sensor}), 3)
    za = cv2.imread(str(sorted((a / "depth").glob("*.png"))[0]), cv2.IMREAD_UNCHANGED) / 5000.0
    zb = cv2.imread(str(sorted((b / "depth").glob("*.png"))[0]), cv2.IMREAD_UNCHANGED) / 5000.0
    both = (za > 0) & (zb > 0)
    diff = np.abs(za[both] - zb[both])
    assert both.mean() > 0.5 and 0.002 < np.median(diff) < 0.1  # millimetres to centimetres apart, not equal


def test_a_record_without_newer_settings_still_matches(tmp_path: Path) -> None:
    config = family_config("easy", num_frames=2, width=32, height=24)
    record = _record(config, 5)
    old = json.loads(json.dumps(record))
    del old["config"]["sensor"]["depth_offset_m"], old["config"]["sensor"]["depth_offset_deg"]
    (tmp_path / MARKER).write_text(json.dumps(old))
    assert _same_record(tmp_path, record) is True
    assert _same_record(tmp_path, _record(config, 6)) is False
