"""Real-sensor effects of the synthetic generator, each measured in the rendered output: depth scale,
disparity-bias distortion, rolling shutter, colour/depth time offset, the recorded true values, the
real-like families, and the original families left exactly as they were."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from stages.synth import (
    BASE_FAMILIES,
    FAMILIES,
    REAL_LIKE,
    SensorConfig,
    family_config,
    is_family,
    prepare_sequence,
    read_sensor_truth,
    write_sequence,
)
from stages.synth.render import Renderer, RenderedFrame
from stages.synth.sensor import ColorCamera, depth_sensor, depth_to_png_units, disparity_bias
from stages.synth.writer import MARKER, _rng

ORIGINAL_FAMILIES = ("easy", "fast_motion", "low_texture", "repetitive_texture", "lighting_change", "depth_holes",
                     "long_loop", "misregistered_depth")
NEW_KNOBS = {"depth_scale": 1.0, "depth_time_offset_s": 0.0, "rolling_shutter_s": 0.0, "covered_fraction": (0.0, 0.0),
             "depth_distortion_radial_px": 0.0, "depth_distortion_field_px": 0.0}


def _flat(z: float | np.ndarray, shape: tuple[int, int] = (60, 80)) -> RenderedFrame:
    H, W = shape
    depth = np.broadcast_to(np.asarray(z, dtype=np.float32), (H, W)).copy()
    return RenderedFrame(
        depth=depth, radiance=np.full((H, W, 3), 0.2, np.float32), albedo=np.full((H, W, 3), 0.5, np.float32),
        normal=np.zeros((H, W, 3), np.float32), points=np.zeros((H, W, 3), np.float32),
        cos_incidence=np.ones((H, W), np.float32), highlight=np.zeros((H, W), np.float32),
        absorbing=np.zeros((H, W), bool), object_index=np.zeros((H, W), np.int32),
    )


def _read_depth(path: Path) -> np.ndarray:
    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED).astype(np.float64) / 5000.0


def test_original_families_have_every_new_effect_off() -> None:
    assert set(ORIGINAL_FAMILIES) <= set(FAMILIES)
    for family in ORIGINAL_FAMILIES:
        sensor = family_config(family).sensor
        assert {k: getattr(sensor, k) for k in NEW_KNOBS} == NEW_KNOBS, family
        assert disparity_bias(sensor, 8, 6, np.random.default_rng(0)) is None


def test_writer_output_without_new_effects_is_the_plain_render(tmp_path: Path) -> None:
    """With the new knobs off the writer takes the old path: one global-shutter render per frame at its time."""
    config = family_config("easy", num_frames=2, width=48, height=36)
    seq = write_sequence(tmp_path / "seq", config, seed=21)
    setup = prepare_sequence(config, 21)
    renderer = Renderer(setup.scene, config.intrinsics, 48, 36, shadows=config.scene.shadows, ambient=config.scene.ambient)
    frame = renderer.render(setup.poses[1], setup.schedule(float(setup.rel_times[1])))
    expected = depth_to_png_units(depth_sensor(frame, config.sensor, config.intrinsics[0], _rng(21, 4, 1)))
    written = cv2.imread(str(sorted((seq / "depth").glob("*.png"))[1]), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(written, expected)


def test_depth_scale_multiplies_every_depth() -> None:
    config = dataclasses.replace(SensorConfig.ideal(), depth_scale=0.97)
    z = np.linspace(0.5, 5.0, 60 * 80, dtype=np.float32).reshape(60, 80)
    out = depth_sensor(_flat(z), config, 500.0, np.random.default_rng(0))
    np.testing.assert_allclose(out, 0.97 * z, rtol=1e-6)


def test_radial_disparity_bias_grows_towards_the_corners_and_with_depth_squared() -> None:
    config = dataclasses.replace(SensorConfig.ideal(), depth_distortion_radial_px=0.1)
    bias = disparity_bias(config, 80, 60, np.random.default_rng(0))
    assert bias is not None and abs(bias[30, 40]) < 0.01 * 0.1 and abs(bias[0, 0] / 0.1 - 1.0) < 0.05
    fb = config.sensor_focal_px * config.baseline_m
    errors = {}
    for z in (1.0, 3.0):
        out = depth_sensor(_flat(z), config, 500.0, np.random.default_rng(0), bias)
        errors[z] = float(z - out[0, 0])
        assert abs(errors[z] / (z * z * 0.1 / fb) - 1.0) < 0.05  # dz = z^2 * d(disparity) / (f b)
        assert abs(float(out[30, 40]) - z) < 1e-3 * z * z
    assert 8.0 < errors[3.0] / errors[1.0] < 9.5


def test_low_frequency_bias_field_is_smooth_with_the_requested_spread() -> None:
    config = dataclasses.replace(SensorConfig.ideal(), depth_distortion_field_px=0.05)
    bias = disparity_bias(config, 160, 120, np.random.default_rng(3))
    assert bias is not None and abs(float(bias.std()) / 0.05 - 1.0) < 1e-6
    assert np.abs(np.diff(bias, axis=1)).max() < 0.05 * 0.1  # at most ~1.5 cycles per image: smooth
    assert not np.array_equal(bias, disparity_bias(config, 160, 120, np.random.default_rng(4)))
    with pytest.raises(ValueError, match="baseline_m"):
        dataclasses.replace(config, baseline_m=0.0)


def _moving(config_family: str = "fast_motion", **sensor: float):
    config = family_config(config_family, num_frames=4, width=64, height=48)
    return dataclasses.replace(config, sensor=dataclasses.replace(SensorConfig.ideal(), **sensor))


def test_rolling_shutter_rows_match_the_poses_at_their_own_times() -> None:
    config = _moving()
    setup = prepare_sequence(config, 5)
    renderer = Renderer(setup.scene, config.intrinsics, 64, 48, shadows=False)
    t0, readout = 0.05, 0.04
    row_times = t0 + (np.arange(48) / 47 - 0.5) * readout
    rolling = renderer.render(setup.path.world_from_cam(row_times))
    for v in (0, 13, 30, 47):
        own = renderer.render(setup.path.world_from_cam(np.array([row_times[v]]))[0])
        np.testing.assert_allclose(rolling.depth[v], own.depth[v], atol=1e-4)
        np.testing.assert_allclose(rolling.points[v], own.points[v], atol=1e-4)
    middle = renderer.render(setup.path.world_from_cam(np.array([t0]))[0])
    assert np.abs(rolling.depth[0] - middle.depth[0]).max() > 1e-3  # the top row was seen earlier
    with pytest.raises(ValueError, match="per-row poses"):
        renderer.render(setup.path.world_from_cam(row_times[:10]))


def test_written_colour_image_is_the_rolling_shutter_render(tmp_path: Path) -> None:
    config = _moving(rolling_shutter_s=0.03)
    seq = write_sequence(tmp_path / "rs", config, seed=5)
    setup = prepare_sequence(config, 5)
    renderer = Renderer(setup.scene, config.intrinsics, 64, 48, shadows=config.scene.shadows, ambient=config.scene.ambient)
    camera = ColorCamera(config.sensor, 1 / config.fps)
    rgb_files = sorted((seq / "rgb").glob("*.png"))
    k = 2
    for i in range(k + 1):  # the exposure state carries over frames
        rows = setup.path.world_from_cam(float(setup.rel_times[i]) + (np.arange(48) / 47 - 0.5) * 0.03)
        expected = camera.capture(renderer.render(rows, setup.schedule(float(setup.rel_times[i]))), _rng(5, 4, i))
    written = cv2.cvtColor(cv2.imread(str(rgb_files[k])), cv2.COLOR_BGR2RGB)
    assert np.array_equal(written, expected)
    # ...while the depth of that frame is a global-shutter image at the frame time
    depth = _read_depth(sorted((seq / "depth").glob("*.png"))[k])
    global_depth = renderer.render(setup.poses[k]).depth
    both = (depth > 0) & (global_depth > 0)
    assert both.mean() > 0.9 and np.abs(depth[both] - global_depth[both]).max() < 2e-4


def test_depth_is_measured_at_the_offset_time_while_files_carry_the_frame_time(tmp_path: Path) -> None:
    config = _moving(depth_time_offset_s=0.025)
    seq = write_sequence(tmp_path / "dt", config, seed=6)
    setup = prepare_sequence(config, 6)
    renderer = Renderer(setup.scene, config.intrinsics, 64, 48, shadows=False)
    names = [line.split()[0] for line in (seq / "depth.txt").read_text().splitlines() if not line.startswith("#")]
    assert names == [line.split()[0] for line in (seq / "rgb.txt").read_text().splitlines() if not line.startswith("#")]
    for k in (0, 3):
        depth = _read_depth(seq / "depth" / f"{names[k]}.png")
        later = renderer.render(setup.path.world_from_cam(np.array([setup.rel_times[k] + 0.025]))[0]).depth
        now = renderer.render(setup.poses[k]).depth
        both = (depth > 0) & (later > 0) & (now > 0)
        assert both.mean() > 0.9
        assert np.abs(depth[both] - later[both]).max() < 2e-4  # the PNG's 1/5000 m step
        assert np.median(np.abs(depth[both] - now[both])) > 5 * 2e-4  # not the frame-time view


def test_true_calibration_is_recorded_and_readable(tmp_path: Path) -> None:
    large = family_config("misregistered_depth_large", num_frames=1, width=32, height=24)
    seq = write_sequence(tmp_path / "large", large, seed=1)
    truth = json.loads((seq / MARKER).read_text())["sensor_truth"]
    assert 0.02 < truth["colour_from_depth_translation_m"] < 0.04 and 0.8 < truth["colour_from_depth_rotation_deg"] < 1.2
    offset = np.array(truth["colour_from_depth"])
    np.testing.assert_allclose(offset[:3, 3], large.sensor.depth_offset_m)
    np.testing.assert_allclose(offset[:3, :3] @ offset[:3, :3].T, np.eye(3), atol=1e-12)
    assert read_sensor_truth(seq) == truth
    timing = read_sensor_truth(write_sequence(tmp_path / "ts", family_config("time_offset_depth_scale", num_frames=1,
                                                                           width=32, height=24), seed=1))
    assert 0.02 <= timing["depth_time_offset_s"] <= 0.03 and abs(timing["depth_scale"] - 1.0) == pytest.approx(0.03)
    assert timing["colour_from_depth"] == np.eye(4).tolist()
    # an older record without the key: the truth comes from its config
    record = json.loads((seq / MARKER).read_text())
    del record["sensor_truth"]
    (seq / MARKER).write_text(json.dumps(record))
    assert read_sensor_truth(seq) == truth
    (seq / MARKER).write_text("{")
    with pytest.raises(ValueError, match="synth.json"):
        read_sensor_truth(seq)


def test_real_like_families_add_the_sensor_profile_to_their_base() -> None:
    for name in ("real_easy", "real_fast_motion", "real_low_texture"):
        assert name in FAMILIES
    for base in BASE_FAMILIES:
        real, plain = family_config(f"real_{base}"), family_config(base)
        assert is_family(f"real_{base}") and real.family == f"real_{base}"
        assert real.scene == plain.scene and real.trajectory == plain.trajectory and real.num_frames == plain.num_frames
        assert real.sensor.rolling_shutter_s == REAL_LIKE["rolling_shutter_s"] > 0
        assert real.sensor.has_distortion and real.sensor.depth_time_offset_s > 0 and real.sensor.depth_scale != 1.0
        assert real.sensor.depth_offset_m == plain.sensor.depth_offset_m  # the base family's own offset stays
        assert real.sensor.depth_noise_quadratic >= plain.sensor.depth_noise_quadratic
    assert not is_family("real_real_easy") and not is_family("underwater")
    with pytest.raises(ValueError, match="real_<family>"):
        family_config("real_underwater")


def test_real_like_depth_error_grows_with_distance_and_is_quantised() -> None:
    """The profile's depth error (noise + distortion + quantisation) on flat walls at 1 m and 3 m."""
    sensor = family_config("real_easy").sensor
    bias = disparity_bias(sensor, 160, 120, np.random.default_rng(0))
    spread = {}
    for z in (1.0, 3.0):
        out = depth_sensor(_flat(z, (120, 160)), dataclasses.replace(sensor, speckle_dropout=0.0, edge_dropout=False),
                           160.0, np.random.default_rng(1), bias)
        err = out[out > 0] / sensor.depth_scale - z
        spread[z] = float(np.std(err))
        levels = np.unique(np.round(out[out > 0] / sensor.depth_scale, 6))
        fb = sensor.sensor_focal_px * sensor.baseline_m
        step = z * z * sensor.disparity_step_px / fb  # the quantisation step in z near z
        assert np.median(np.diff(levels)) == pytest.approx(step, rel=0.1)
    assert spread[3.0] > 5 * spread[1.0]


def test_covered_frames_are_dark_without_depth_and_leave_the_exposure_alone(tmp_path: Path) -> None:
    config = family_config("covered_gap", num_frames=10, width=32, height=24)
    covered = [i for i in range(10) if config.sensor.covered(i, 10)]
    assert covered == [5] and read_sensor_truth(write_sequence(tmp_path / "gap", config, seed=2))["covered_frames"] == [5]
    plain = write_sequence(tmp_path / "plain", dataclasses.replace(config, sensor=dataclasses.replace(
        config.sensor, covered_fraction=(0.0, 0.0))), seed=2)
    rgb = sorted((tmp_path / "gap" / "rgb").glob("*.png"))
    depth = sorted((tmp_path / "gap" / "depth").glob("*.png"))
    assert cv2.imread(str(rgb[5])).mean() < 6 and not cv2.imread(str(depth[5]), cv2.IMREAD_UNCHANGED).any()
    assert rgb[4].read_bytes() == (plain / "rgb" / rgb[4].name).read_bytes()  # before the gap: the same images
    for k in (4, 6, 9):
        assert depth[k].read_bytes() == (plain / "depth" / depth[k].name).read_bytes()
        # after it the exposure carries on from frame 4 (one drift step fewer): about the same brightness,
        # not a camera that metered a black frame
        ours, theirs = (cv2.imread(str(p)).astype(float) for p in (rgb[k], plain / "rgb" / rgb[k].name))
        assert abs(ours.mean() - theirs.mean()) < 0.05 * theirs.mean()
    with pytest.raises(ValueError, match="covered_fraction"):
        dataclasses.replace(config.sensor, covered_fraction=(0.6, 0.5))


def test_motion_blur_keeps_the_rolling_shutter() -> None:
    """A rolling-shutter frame's points do not project onto their own pixels under the frame time's pose. The
    blur must average only the motion during the exposure, as for a global-shutter frame, and leave the rows
    where they are (before generator version 2 it measured the flow from the pixel grid and moved every row
    back to the frame time)."""
    frame = _flat(2.0)
    H, W = frame.depth.shape
    rng = np.random.default_rng(0)
    frame.radiance[:] = rng.uniform(0.1, 0.9, frame.radiance.shape).astype(np.float32)
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    skew = 3.0 * (v / (H - 1) - 0.5)  # where each row's points project at the frame time: 3 px of skew
    speed = 225.0  # px/s to the right: 4.5 px during a 20 ms exposure

    def rolling(points: np.ndarray, tau: float) -> np.ndarray:
        return np.stack([(u + skew + speed * tau).ravel(), v.ravel()], 1)

    def global_shutter(points: np.ndarray, tau: float) -> np.ndarray:
        return np.stack([(u + speed * tau).ravel(), v.ravel()], 1)

    from stages.synth.sensor import _motion_blur

    expected = _motion_blur(frame, frame.radiance, 0.02, global_shutter)
    assert np.abs(expected - frame.radiance).max() > 0.1  # the motion blurs
    kept = _motion_blur(frame, frame.radiance, 0.02, rolling, rolling_shutter=True)
    np.testing.assert_allclose(kept, expected, atol=1e-5)
    undone = _motion_blur(frame, frame.radiance, 0.02, rolling, rolling_shutter=False)
    assert np.abs(undone - expected).max() > 0.1  # measured from the grid, the skew is taken for motion
