"""The difficulty families change what they claim to: texture, lighting, depth holes, motion."""

from __future__ import annotations

import dataclasses
import zlib

import numpy as np
import pytest

from stages.synth import SceneConfig, family_config, prepare_sequence, write_demo
from stages.synth.lighting import LightSchedule
from stages.synth.render import Renderer
from stages.synth.sensor import ColorCamera, depth_sensor
from stages.synth.writer import DEMO_SEQUENCES, derive_seed


def _first_frame(family: str, seed: int = 0, size: tuple[int, int] = (80, 60)) -> tuple[np.ndarray, np.ndarray]:
    config = family_config(family, num_frames=30, width=size[0], height=size[1])
    setup = prepare_sequence(config, derive_seed(seed, zlib.crc32(family.encode())))
    frame = Renderer(setup.scene, config.intrinsics, *size).render(setup.poses[0])
    rng = np.random.default_rng(0)
    depth = depth_sensor(frame, config.sensor, config.intrinsics[0], rng)
    rgb = ColorCamera(config.sensor, 1 / config.fps).capture(frame, rng)
    return rgb, depth


def _albedo_detail(family: str, seed: int) -> float:
    """Mean relative albedo gradient of the first frame (texture richness, independent of lighting)."""
    config = family_config(family, num_frames=30, width=80, height=60)
    setup = prepare_sequence(config, seed)
    frame = Renderer(setup.scene, config.intrinsics, 80, 60, shadows=False).render(setup.poses[0])
    lum = frame.albedo.mean(axis=2)
    same = frame.object_index[:, 1:] == frame.object_index[:, :-1]  # within surfaces, not at object edges
    grad = np.abs(np.diff(lum, axis=1))[same]
    return float(grad.mean() / lum.mean())


def test_low_texture_has_far_less_detail_than_easy() -> None:
    low = np.median([_albedo_detail("low_texture", s) for s in range(3)])
    rich = np.median([_albedo_detail("easy", s) for s in range(3)])
    assert low < 0.4 * rich


def test_depth_holes_family_loses_much_more_depth() -> None:
    # 160x120: one-pixel edge losses would dominate a tinier image.
    missing = {f: np.mean([(_first_frame(f, s, (160, 120))[1] == 0).mean() for s in range(2)]) for f in ("easy", "depth_holes")}
    assert missing["easy"] < 0.15
    assert missing["depth_holes"] > missing["easy"] + 0.2


def test_light_schedules() -> None:
    rng = np.random.default_rng(0)
    t = np.linspace(0, 10, 301)
    steady = LightSchedule(SceneConfig(), 2, 10.0, rng)
    assert np.allclose([steady(x) for x in t], 1.0)
    for mode in ("dim", "switch", "both"):
        sched = LightSchedule(dataclasses.replace(SceneConfig(), light_change=mode, light_change_amount=0.8), 2, 10.0, rng)
        values = np.array([sched(x) for x in t])
        assert values.min() < 0.25 and values.max() <= 1.0 and values.min() >= 0.0
        assert np.abs(np.diff(values, axis=0)).max() < 0.3  # ramps, not single-frame jumps at 30 fps
    with pytest.raises(ValueError, match="light_change"):
        LightSchedule(dataclasses.replace(SceneConfig(), light_change="disco"), 1, 1.0, rng)


def test_lighting_change_varies_image_brightness_more_than_easy() -> None:
    def brightness_range(family: str) -> float:
        config = family_config(family, num_frames=150, width=32, height=24)
        setup = prepare_sequence(config, derive_seed(1, zlib.crc32(family.encode())))
        renderer = Renderer(setup.scene, config.intrinsics, 32, 24, shadows=False)
        camera = ColorCamera(config.sensor, 1 / config.fps)
        means = []
        for i in range(0, 150, 5):
            frame = renderer.render(setup.poses[i], setup.schedule(float(setup.rel_times[i])))
            means.append(camera.capture(frame, np.random.default_rng(i)).mean())
        return float(np.ptp(means) / np.mean(means))

    assert brightness_range("lighting_change") > 1.5 * brightness_range("easy")


@pytest.mark.slow
def test_demo_dataset_renders_and_ingests(tmp_path) -> None:
    paths = write_demo(tmp_path)
    assert tuple(p.name for p in paths) == DEMO_SEQUENCES
    try:
        from stages.ingest import IngestConfig, discover_sequences, ingest_sequence
    except ImportError as exc:
        pytest.skip(f"stages.ingest is not importable yet ({exc})")
    for ref in discover_sequences("demo", tmp_path, None):
        seq = ingest_sequence(ref, "demo", IngestConfig())
        assert seq.sequence["status"] == "ok" and seq.frames.num_rows >= 30
