"""Writing sequences: ETH3D layout and formats, determinism, skip/overwrite, crash safety, suite and demo."""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path

import cv2
import numpy as np
import pytest

import stages.synth.writer as writer
from stages.common import read_tum_trajectory
from stages.synth import (
    DATASET_LIST,
    DEMO_SEQUENCES,
    FAMILIES,
    SensorConfig,
    SynthConfig,
    SynthOutputError,
    config_from_dict,
    config_to_dict,
    demo_configs,
    family_config,
    frame_timestamps,
    write_sequence,
    write_sequences,
    write_suite,
)

SMALL = dict(num_frames=3, width=40, height=30)


def _small(family: str = "easy", **overrides) -> SynthConfig:
    return dataclasses.replace(family_config(family, **SMALL), **overrides)


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_layout_and_formats(tmp_path: Path) -> None:
    config = _small(start_time_s=0.0)
    seq = write_sequence(tmp_path / "seq", config, seed=5)
    assert seq == tmp_path / "seq"
    names = [f"{t:.6f}" for t in np.arange(3) / 30.0]
    assert names == ["0.000000", "0.033333", "0.066667"]
    for n in names:
        rgb = cv2.imread(str(seq / "rgb" / f"{n}.png"), cv2.IMREAD_UNCHANGED)
        depth = cv2.imread(str(seq / "depth" / f"{n}.png"), cv2.IMREAD_UNCHANGED)
        assert rgb.shape == (30, 40, 3) and rgb.dtype == np.uint8
        assert depth.shape == (30, 40) and depth.dtype == np.uint16
        assert 0.2 * 5000 < np.median(depth[depth > 0]) < 8 * 5000  # metres * 5000 of an indoor room
    data_lines = lambda f: [l for l in (seq / f).read_text().splitlines() if not l.startswith("#")]  # noqa: E731
    assert data_lines("rgb.txt") == [f"{n} rgb/{n}.png" for n in names]
    assert data_lines("depth.txt") == [f"{n} depth/{n}.png" for n in names]
    assert (seq / "associated.txt").read_text().splitlines() == [f"{n} rgb/{n}.png {n} depth/{n}.png" for n in names]
    fx, fy, cx, cy = (float(v) for v in (seq / "calibration.txt").read_text().split())
    assert (fx, fy, cx, cy) == (525.0 * 40 / 640, 525.0 * 40 / 640, 19.5, 14.5)
    assert (seq / "groundtruth.txt").read_text().startswith("# timestamp tx ty tz qx qy qz qw\n")
    gt = read_tum_trajectory(seq / "groundtruth.txt")
    assert np.allclose(gt.timestamps, [float(n) for n in names])
    record = json.loads((seq / "synth.json").read_text())
    assert record["seed"] == 5 and record["version"] == writer.record_version(config)
    assert config_from_dict(record["config"]) == config
    assert (tmp_path / DATASET_LIST).read_text() == "seq\n"
    assert not list(tmp_path.glob(".*"))  # no partial folder left behind


def test_eth3d_resolution(tmp_path: Path) -> None:
    config = family_config("lighting_change", num_frames=1, width=739, height=458)
    seq = write_sequence(tmp_path / "eth", config, seed=0)
    rgb = cv2.imread(str(seq / "rgb" / "1000.000000.png"), cv2.IMREAD_UNCHANGED)
    depth = cv2.imread(str(seq / "depth" / "1000.000000.png"), cv2.IMREAD_UNCHANGED)
    assert rgb.shape == (458, 739, 3) and depth.shape == (458, 739)
    assert (seq / "calibration.txt").read_text().split()[2:] == ["369.0", "228.5"]


def test_groundtruth_matches_the_rendered_poses(tmp_path: Path) -> None:
    config = _small()
    seq = write_sequence(tmp_path / "s", config, seed=2)
    gt = read_tum_trajectory(seq / "groundtruth.txt")
    setup = writer.prepare_sequence(config, 2)
    assert np.allclose(gt.world_from_cam, setup.poses, atol=1e-8)
    assert np.array_equal(gt.timestamps, frame_timestamps(config))


def test_same_seed_gives_identical_files(tmp_path: Path) -> None:
    config = _small("depth_holes")
    a = _files(write_sequence(tmp_path / "a" / "seq", config, seed=9))
    b = _files(write_sequence(tmp_path / "b" / "seq", config, seed=9))
    assert a == b
    c = _files(write_sequence(tmp_path / "c" / "seq", config, seed=10))
    assert a.keys() == c.keys() and a["rgb/1000.000000.png"] != c["rgb/1000.000000.png"]


def test_skip_mismatch_and_overwrite(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    config = _small(num_frames=2)
    seq = write_sequence(tmp_path / "seq", config, seed=1)
    stamp = (seq / "synth.json").stat().st_mtime_ns
    with caplog.at_level(logging.INFO, logger="syncpose.synth"):
        write_sequence(tmp_path / "seq", config, seed=1)
    assert "Skipping seq: already rendered" in caplog.text
    assert (seq / "synth.json").stat().st_mtime_ns == stamp
    other = dataclasses.replace(config, fps=15.0)
    with pytest.raises(SynthOutputError, match="different config"):
        write_sequence(tmp_path / "seq", other, seed=1)
    with pytest.raises(SynthOutputError, match="different config"):
        write_sequence(tmp_path / "seq", config, seed=2)
    write_sequence(tmp_path / "seq", other, seed=1, overwrite=True)
    assert config_from_dict(json.loads((seq / "synth.json").read_text())["config"]).fps == 15.0
    assert len(list((seq / "rgb").iterdir())) == 2
    (tmp_path / "foreign").mkdir()
    with pytest.raises(SynthOutputError, match="not a finished synthetic sequence"):
        write_sequence(tmp_path / "foreign", config, seed=1)


def test_crash_leaves_only_a_hidden_partial_that_is_redone(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    config = _small(num_frames=2)
    real = writer._render_into

    def crash(folder: Path, *args, **kwargs) -> None:
        (folder / "rgb").mkdir()
        raise KeyboardInterrupt

    monkeypatch.setattr(writer, "_render_into", crash)
    with pytest.raises(KeyboardInterrupt):
        write_sequence(tmp_path / "seq", config, seed=1)
    assert not (tmp_path / "seq").exists() and (tmp_path / ".seq.partial").is_dir()
    monkeypatch.setattr(writer, "_render_into", real)
    write_sequence(tmp_path / "seq", config, seed=1)
    assert (tmp_path / "seq" / "synth.json").is_file() and not (tmp_path / ".seq.partial").exists()


def test_write_sequences_names_seeds_and_list(tmp_path: Path) -> None:
    config = _small(num_frames=1)
    (tmp_path / DATASET_LIST).write_text("existing_seq\n")
    paths = write_sequences(tmp_path, 3, config, seed=4, prefix="room")
    assert [p.name for p in paths] == ["room_00", "room_01", "room_02"]
    seeds = [json.loads((p / "synth.json").read_text())["seed"] for p in paths]
    assert len(set(seeds)) == 3
    assert (tmp_path / DATASET_LIST).read_text().splitlines() == ["existing_seq", "room_00", "room_01", "room_02"]
    first = (tmp_path / "room_00" / "rgb" / "1000.000000.png").read_bytes()
    assert first != (tmp_path / "room_01" / "rgb" / "1000.000000.png").read_bytes()


def test_suite_has_every_family(tmp_path: Path) -> None:
    paths = write_suite(tmp_path, seed=0, per_family=1, num_frames=1, width=32, height=24)
    assert [p.name for p in paths] == [f"{f}_00" for f in FAMILIES]
    for family, p in zip(FAMILIES, paths):
        record = json.loads((p / "synth.json").read_text())
        assert record["config"]["family"] == family
        assert record["config"]["num_frames"] == 1 and record["config"]["width"] == 32
    assert (tmp_path / DATASET_LIST).read_text().splitlines() == sorted(f"{f}_00" for f in FAMILIES)


def test_family_configs_differ_where_they_should() -> None:
    easy = family_config("easy")
    assert (easy.width, easy.height, easy.fps) == (640, 480, 30.0)
    assert family_config("long_loop").num_frames >= 600 and family_config("long_loop").trajectory.loops >= 1.5
    assert family_config("fast_motion").trajectory.turn_rate_dps > 3 * easy.trajectory.turn_rate_dps
    assert family_config("low_texture").scene.texture_style == "low"
    assert family_config("repetitive_texture").scene.texture_style == "repetitive"
    assert family_config("lighting_change").scene.light_change != "none"
    assert family_config("depth_holes").scene.ir_absorbing > 0
    eth = family_config("easy", num_frames=20, width=739, height=458, fps=15)
    assert (eth.num_frames, eth.width, eth.height, eth.fps) == (20, 739, 458, 15.0)
    assert eth.intrinsics[2:] == (369.0, 228.5)
    with pytest.raises(ValueError, match="unknown synth family"):
        family_config("underwater")
    with pytest.raises(ValueError, match="num_frames"):
        family_config("easy", num_frames=0)


def test_config_round_trips_through_json() -> None:
    for family in FAMILIES:
        config = family_config(family)
        assert config_from_dict(json.loads(json.dumps(config_to_dict(config)))) == config
    ideal = dataclasses.replace(family_config("easy"), sensor=SensorConfig.ideal())
    text = json.dumps(config_to_dict(ideal), allow_nan=False)  # strict JSON: inf is written as a string
    assert config_from_dict(json.loads(text)) == ideal
    with pytest.raises(ValueError, match="unknown SynthConfig keys"):
        config_from_dict({"colour": 1})


def test_demo_is_small() -> None:
    configs = demo_configs()
    assert tuple(n for n, _ in configs) == DEMO_SEQUENCES and 2 <= len(configs) <= 3
    assert sum(c.num_frames * c.width * c.height for _, c in configs) <= 150 * 320 * 240
    assert configs[0][1].family == "easy"
