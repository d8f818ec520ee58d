"""Ray casting geometry (pixel centres, z-depth, surface hits), frame overlap, and the sensor models."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest

from stages.common import read_tum_trajectory
from stages.synth import SensorConfig, family_config, prepare_sequence, write_sequence
from stages.synth.render import Renderer, RenderedFrame, pixel_rays
from stages.synth.scene import Light, SceneObject, SynthScene, box_mesh
from stages.synth.sensor import ColorCamera, depth_sensor, depth_to_png_units
from stages.synth.textures import Material, linear_to_srgb


def _plane_scene(normal_tilt_deg: float = 30.0) -> tuple[SynthScene, np.ndarray, float]:
    """A large thin slab whose front face is the plane n . x = d, tilted about the camera y axis."""
    angle = np.deg2rad(normal_tilt_deg)
    v, t = box_mesh((20.0, 20.0, 0.1))
    # The slab spans n . x in [d, d + 0.1]; its face n . x = d looks at the camera at the origin.
    R = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    d = 2.0
    centre = R @ np.array([0.0, 0.0, d])
    obj = SceneObject("slab", v, t, R, centre, Material("plaster", ((0.5, 0.5, 0.5),)))
    scene = SynthScene([obj], [Light(np.array([0.0, 0.0, 0.0]), 1.0, np.ones(3))], (10.0, 10.0, 10.0))
    normal = R @ np.array([0.0, 0.0, 1.0])
    return scene, normal, d


def test_rays_pass_through_pixel_centres_and_depth_is_z() -> None:
    scene, n, d = _plane_scene(35.0)
    K = (60.0, 55.0, 31.5, 23.5)
    frame = Renderer(scene, K, 64, 48, shadows=False).render(np.eye(4))
    rays = pixel_rays(K, 64, 48)
    # Exact z of the plane n . (z * ray) = d along the ray through pixel (u, v) = K^-1 [u, v, 1].
    z_true = d / (rays @ n)
    assert np.max(np.abs(frame.depth - z_true)) < 1e-5
    # A half-pixel shift of the rays would show up as a depth error of about z * tan * 0.5 / f.
    shifted = d / (pixel_rays((60.0, 55.0, 31.0, 23.0), 64, 48) @ n)
    assert np.max(np.abs(shifted - z_true)) > 1e-3


def test_written_depth_back_projects_onto_the_scene_surface(tmp_path: Path) -> None:
    """Depth PNG + groundtruth.txt + calibration.txt, as a reader sees them, land on the true surfaces."""
    config = dataclasses.replace(family_config("easy", num_frames=3, width=96, height=72), sensor=SensorConfig.ideal())
    seq = write_sequence(tmp_path / "seq", config, seed=11)
    fx, fy, cx, cy = (float(v) for v in (seq / "calibration.txt").read_text().split())
    gt = read_tum_trajectory(seq / "groundtruth.txt")
    scene = prepare_sequence(config, seed=11).scene  # the same room, rebuilt from the seed
    rays = pixel_rays((fx, fy, cx, cy), config.width, config.height).reshape(-1, 3)
    for line, pose in zip((seq / "associated.txt").read_text().splitlines(), gt.world_from_cam):
        depth = cv2.imread(str(seq / line.split()[3]), cv2.IMREAD_UNCHANGED).astype(np.float64).reshape(-1) / 5000.0
        valid = depth > 0
        assert valid.mean() > 0.99  # a closed room, ideal sensor: depth everywhere
        world = (rays[valid] * depth[valid, None]) @ pose[:3, :3].T + pose[:3, 3]
        dist = scene.raycaster.compute_distance(o3d.core.Tensor(world.astype(np.float32))).numpy()
        assert np.median(dist) < 1e-3
        assert np.quantile(dist, 0.99) < 2e-3
    # With the default (noisy) sensor the error is larger but still centred on the surface.
    noisy = write_sequence(tmp_path / "noisy", dataclasses.replace(config, sensor=SensorConfig()), seed=11)
    depth = cv2.imread(str(next((noisy / "depth").iterdir())), cv2.IMREAD_UNCHANGED).astype(np.float64).reshape(-1) / 5000.0
    valid = depth > 0
    world = (rays[valid] * depth[valid, None]) @ gt.world_from_cam[0, :3, :3].T + gt.world_from_cam[0, :3, 3]
    dist = scene.raycaster.compute_distance(o3d.core.Tensor(world.astype(np.float32))).numpy()
    assert 1e-3 < np.median(dist) < 3e-2


def _overlap(depth_a: np.ndarray, pose_a: np.ndarray, depth_b: np.ndarray, pose_b: np.ndarray, K: tuple) -> float:
    """Share of frame a's valid pixels that are visible (same surface) in frame b."""
    H, W = depth_a.shape
    fx, fy, cx, cy = K
    rays = pixel_rays(K, W, H).reshape(-1, 3)
    za = depth_a.reshape(-1)
    ok = za > 0
    world = (rays[ok] * za[ok, None]) @ pose_a[:3, :3].T + pose_a[:3, 3]
    pb = (world - pose_b[:3, 3]) @ pose_b[:3, :3]
    z = pb[:, 2]
    u = np.rint(fx * pb[:, 0] / z + cx).astype(int)
    v = np.rint(fy * pb[:, 1] / z + cy).astype(int)
    inside = (z > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    same = np.zeros_like(inside)
    zb = depth_b[v[inside], u[inside]]
    same[inside] = np.abs(zb - z[inside]) < 0.02 * z[inside]
    return float(same.mean())


@pytest.mark.parametrize("family", ["easy", "fast_motion"])
def test_consecutive_frames_overlap(family: str) -> None:
    config = dataclasses.replace(family_config(family, num_frames=4, width=64, height=48), sensor=SensorConfig.ideal())
    setup = prepare_sequence(config, seed=3)
    renderer = Renderer(setup.scene, config.intrinsics, config.width, config.height, shadows=False)
    depths = [renderer.render(p).depth for p in setup.poses]
    for i in range(len(depths) - 1):
        share = _overlap(depths[i], setup.poses[i], depths[i + 1], setup.poses[i + 1], config.intrinsics)
        assert share > (0.9 if family == "easy" else 0.6), (i, share)


def _fake_frame(depth: float | np.ndarray, shape: tuple[int, int] = (100, 100), cos: float = 1.0, albedo: float = 0.5) -> RenderedFrame:
    H, W = shape
    z = np.broadcast_to(np.asarray(depth, dtype=np.float32), (H, W)).copy()
    return RenderedFrame(
        depth=z, radiance=np.full((H, W, 3), 0.2, np.float32), albedo=np.full((H, W, 3), albedo, np.float32),
        normal=np.zeros((H, W, 3), np.float32), points=np.zeros((H, W, 3), np.float32),
        cos_incidence=np.full((H, W), cos, np.float32), highlight=np.zeros((H, W), np.float32),
        absorbing=np.zeros((H, W), bool), object_index=np.zeros((H, W), np.int32),
    )


def test_depth_noise_grows_with_distance() -> None:
    config = dataclasses.replace(SensorConfig.ideal(), depth_noise_base_m=0.0005, depth_noise_quadratic=0.0014)
    rng = np.random.default_rng(0)
    for z in (1.0, 3.0):
        measured = depth_sensor(_fake_frame(z, (200, 200)), config, 500.0, rng)
        expected = 0.0005 + 0.0014 * z * z
        assert abs(float(np.std(measured - z)) / expected - 1.0) < 0.05


def test_disparity_quantisation_steps_grow_with_distance() -> None:
    config = dataclasses.replace(SensorConfig.ideal(), disparity_step_px=0.125, baseline_m=0.075, sensor_focal_px=500.0)
    z = np.linspace(0.5, 4.0, 10000, dtype=np.float32).reshape(100, 100)
    # the output focal length (here 50 px, a tiny image) does not change the sensor's own quantisation
    out = depth_sensor(_fake_frame(z), config, 50.0, np.random.default_rng(0)).reshape(-1)
    steps_near = np.unique(out[out < 1.0])
    steps_far = np.unique(out[out > 3.5])
    assert np.median(np.diff(steps_far)) > 10 * np.median(np.diff(steps_near))
    assert np.max(np.abs(out - z.reshape(-1))) < 4.0**2 * 0.125 / (500 * 0.075)


def test_depth_dropouts() -> None:
    config = SensorConfig()
    rng = np.random.default_rng(0)
    assert (depth_sensor(_fake_frame(2.0, cos=np.cos(np.deg2rad(85))), config, 500.0, rng) == 0).all()  # grazing
    assert (depth_sensor(_fake_frame(config.max_range_m + 0.5), config, 500.0, rng) == 0).all()  # too far
    assert (depth_sensor(_fake_frame(2.0, albedo=0.01), config, 500.0, rng) == 0).all()  # dark surface
    ok = depth_sensor(_fake_frame(2.0), config, 500.0, rng)
    assert 0.99 < (ok > 0).mean() < 1.0  # only random speckle dropout
    # a depth step: pixels at the discontinuity are dropped
    step = np.where(np.arange(100)[None, :] < 50, 1.0, 2.0) * np.ones((100, 1))
    edges = depth_sensor(_fake_frame(step), dataclasses.replace(SensorConfig.ideal(), edge_dropout=True), 500.0, rng)
    assert (edges[:, 49:51] == 0).all() and (edges[:, 45] > 0).all() and (edges[:, 55] > 0).all()


def test_png_depth_units_and_range() -> None:
    units = depth_to_png_units(np.array([[0.0, 1.0, 0.0002, 13.2, np.nan]]))
    assert units.dtype == np.uint16 and units.tolist() == [[0, 5000, 1, 0, 0]]


def test_ideal_color_camera_is_exact_and_noise_is_random() -> None:
    frame = _fake_frame(2.0)
    frame.radiance[:] = np.linspace(0.0, 0.5, 100, dtype=np.float32)[None, :, None]
    image = ColorCamera(SensorConfig.ideal(), 1 / 30).capture(frame, np.random.default_rng(0))
    gain = 0.18 / float(frame.radiance.mean())
    assert np.array_equal(image, np.rint(linear_to_srgb(frame.radiance * gain) * 255).astype(np.uint8))
    noisy = ColorCamera(SensorConfig(), 1 / 30).capture(frame, np.random.default_rng(0))
    diff = noisy.astype(int) - image.astype(int)
    assert 0.5 < np.abs(diff).mean() < 10


def test_motion_blur_smears_along_the_flow() -> None:
    frame = _fake_frame(2.0, (20, 40))
    frame.radiance[:] = 0.0
    frame.radiance[:, 20:] = 1.0  # a vertical edge
    config = dataclasses.replace(SensorConfig.ideal(), exposure_time_s=0.01)
    u, v = np.meshgrid(np.arange(40, dtype=np.float32), np.arange(20, dtype=np.float32))
    grid = np.stack([u.ravel(), v.ravel()], 1)

    def project_at(points: np.ndarray, tau: float) -> np.ndarray:
        return grid + np.array([[800.0 * tau, 0.0]], dtype=np.float32)  # 8 px of horizontal motion

    sharp = ColorCamera(config, 1 / 30).capture(frame, np.random.default_rng(0))
    blurred = ColorCamera(config, 1 / 30).capture(frame, np.random.default_rng(0), project_at)
    row_sharp, row_blur = sharp[10, :, 0].astype(int), blurred[10, :, 0].astype(int)
    ramp_sharp = np.count_nonzero((row_sharp > 5) & (row_sharp < row_sharp.max() - 5))
    ramp_blur = np.count_nonzero((row_blur > 5) & (row_blur < row_blur.max() - 5))
    assert ramp_sharp == 0 and 5 <= ramp_blur <= 10


def test_rays_that_miss_have_no_depth() -> None:
    v, t = box_mesh((0.4, 0.4, 0.4))
    # box frame: origin at the bottom centre, z up; rotate so its "up" axis points at the camera (-z)
    box = SceneObject("box", v, t, np.diag([1.0, -1.0, -1.0]), np.array([0.0, 0.0, 1.8]), Material("terrazzo", ((0.5, 0.4, 0.3), (0.1, 0.1, 0.1))))
    scene = SynthScene([box], [Light(np.array([0.0, -1.0, 0.0]), 1.0, np.ones(3))], (5.0, 5.0, 5.0))
    frame = Renderer(scene, (40.0, 40.0, 19.5, 14.5), 40, 30).render(np.eye(4))
    hit = frame.object_index >= 0
    assert 0.05 < hit.mean() < 0.5
    assert np.all(frame.depth[~hit] == 0) and np.all(frame.radiance[~hit] == 0)
    # it spans world z in [1.4, 1.8]: the nearest face is the plane z = 1.4
    assert np.allclose(frame.depth[hit], 1.4, atol=1e-5)
