"""A synthetic RGB-D room with known poses for the joint (dense + sparse) refinement tests.

The room is a box with two boxes standing in it (so every direction is constrained by some surface); depth
maps are ray-cast analytically from the *depth* camera (colour pose moved by a known colour_from_depth
offset and a known time offset along the camera path), optionally scaled; keypoints are random points on
the surfaces seen by the colour camera, their depth read from the depth map at the colour pixel, as the
pipeline's feature stage does. Small images (160 x 120) keep every test at a second or two.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from stages.refine import Tracks
from tests.refine.test_bundle import tracks_from_views

WIDTH, HEIGHT = 160, 120
INTRINSICS = np.array([130.0, 130.0, 79.5, 59.5])
ROOM = (np.array([-3.0, -1.5, -3.0]), np.array([3.0, 1.5, 3.0]))  # the room's box (inside is free space)
OBJECTS = [(np.array([-1.0, 0.5, 1.8]), np.array([-0.2, 1.5, 2.6])),  # boxes standing on the floor (y down)
           (np.array([0.6, 0.9, 1.5]), np.array([1.4, 1.5, 2.1]))]
FPS = 30.0


def pose_at(time_s: np.ndarray) -> np.ndarray:
    """[K] seconds -> [K x 4 x 4] world_from_cam: a hand-held wobble (yaw, pitch and roll oscillating at
    different rates, so that rotation axes and angular velocities vary: what makes the colour-depth offset and
    the time offset observable) while drifting ~0.3 m."""
    t = np.asarray(time_s, dtype=np.float64)
    angles = np.stack([np.radians(15) * np.sin(2 * np.pi * 0.7 * t), np.radians(10) * np.sin(2 * np.pi * 1.1 * t),
                       np.radians(8) * np.sin(2 * np.pi * 0.9 * t + 1.0)], 1)
    position = np.stack([0.3 * t, 0.05 * np.sin(2 * np.pi * 0.8 * t), -1.0 + 0.1 * np.sin(2 * np.pi * 0.5 * t)], 1)
    poses = np.tile(np.eye(4), (len(t), 1, 1))
    poses[:, :3, :3] = Rotation.from_euler("YXZ", angles).as_matrix()
    poses[:, :3, 3] = position
    return poses


def _ray_box(origin: np.ndarray, dirs: np.ndarray, lo: np.ndarray, hi: np.ndarray, inside: bool) -> np.ndarray:
    """[R] distance (in units of dirs) to a box: from inside (the far wall) or outside (the near face); inf = miss."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - origin) / dirs
        t2 = (hi - origin) / dirs
    near = np.nanmax(np.minimum(t1, t2), axis=1)
    far = np.nanmin(np.maximum(t1, t2), axis=1)
    if inside:
        return np.where(far > 0, far, np.inf)
    return np.where((near <= far) & (near > 0), near, np.inf)


def render_depth(world_from_cam: np.ndarray) -> np.ndarray:
    """[H x W] z-depth (m) seen by a pinhole camera with INTRINSICS at world_from_cam [4 x 4]."""
    fx, fy, cx, cy = INTRINSICS
    rows, cols = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float64)
    rays = np.stack([(cols - cx) / fx, (rows - cy) / fy, np.ones_like(cols)], -1).reshape(-1, 3)
    dirs = rays @ world_from_cam[:3, :3].T
    origin = world_from_cam[:3, 3]
    t = _ray_box(origin, dirs, *ROOM, inside=True)
    for lo, hi in OBJECTS:
        t = np.minimum(t, _ray_box(origin, dirs, lo, hi, inside=False))
    return np.where(np.isfinite(t), t, 0.0).reshape(HEIGHT, WIDTH)  # z-depth: rays have z = 1


@dataclass
class DenseScene:
    world_from_cam: np.ndarray  # [N x 4 x 4] ground truth (colour camera)
    timestamps: np.ndarray  # [N]
    intrinsics: np.ndarray  # [N x 4]
    depth_maps: list[np.ndarray]  # what the sensor reports
    tracks: Tracks
    uv: np.ndarray
    z: np.ndarray
    offsets: np.ndarray

    def pixels(self, frame: np.ndarray, keypoint: np.ndarray) -> np.ndarray:
        return self.uv[self.offsets[frame] + keypoint]

    def depths(self, frame: np.ndarray, keypoint: np.ndarray) -> np.ndarray:
        return self.z[self.offsets[frame] + keypoint]

    def edges(self, gaps: tuple[int, ...] = (1, 2, 3)) -> np.ndarray:
        n = len(self.world_from_cam)
        return np.array([(i, i + g) for g in gaps for i in range(n - g)])


def make_dense_scene(n: int = 24, seed: int = 0, colour_from_depth: np.ndarray | None = None,
                     time_offset_s: float = 0.0, depth_scale: float = 1.0, pixel_noise: float = 0.0,
                     depth_noise: float = 0.0, num_points: int = 400, fps: float = FPS) -> DenseScene:
    """N frames at fps; the depth camera sits at world_from_cam(t + time_offset) @ colour_from_depth and reports
    true depth / depth_scale (+ noise growing with z^2 when depth_noise > 0)."""
    rng = np.random.default_rng(seed)
    times = np.arange(n) / fps
    gt = pose_at(times)
    D = np.eye(4) if colour_from_depth is None else colour_from_depth
    depth_poses = pose_at(times + time_offset_s) @ D
    maps = []
    for f in range(n):
        z = render_depth(depth_poses[f]) / depth_scale
        if depth_noise > 0:
            z = np.where(z > 0, z + depth_noise * z**2 * rng.normal(size=z.shape), 0.0)
        maps.append(z)
    # keypoints: surface points seen by the colour camera of a few frames (tracks by construction)
    fx, fy, cx, cy = INTRINSICS
    anchors = rng.integers(0, n, num_points)
    pix = np.stack([rng.uniform(5, WIDTH - 6, num_points), rng.uniform(5, HEIGHT - 6, num_points)], 1)
    world = []
    for k in range(num_points):  # lift the anchor pixel with the true (colour-camera) depth
        zc = render_depth_at(gt[anchors[k]], pix[k])
        ray = np.array([(pix[k, 0] - cx) / fx, (pix[k, 1] - cy) / fy, 1.0]) * zc
        world.append(gt[anchors[k], :3, :3] @ ray + gt[anchors[k], :3, 3])
    world = np.array(world)
    uvs, zs, ids = [], [], []
    for f in range(n):
        cam = (world - gt[f, :3, 3]) @ gt[f, :3, :3]
        zc = cam[:, 2]
        safe = np.where(zc > 0.2, zc, 1.0)
        u, v = fx * cam[:, 0] / safe + cx, fy * cam[:, 1] / safe + cy
        idx = np.flatnonzero((zc > 0.2) & (u > 1) & (u < WIDTH - 2) & (v > 1) & (v < HEIGHT - 2))
        seen = np.abs(zc[idx] - maps[f][np.rint(v[idx]).astype(int), np.rint(u[idx]).astype(int)] * depth_scale) < 0.2
        idx = idx[seen & (np.abs(anchors[idx] - f) <= 4)]  # short tracks, visible points only
        uv = np.stack([u[idx], v[idx]], 1) + rng.normal(0.0, pixel_noise, (len(idx), 2)) if pixel_noise else \
            np.stack([u[idx], v[idx]], 1)
        uvs.append(uv)
        zs.append(maps[f][np.rint(uv[:, 1]).astype(int).clip(0, HEIGHT - 1), np.rint(uv[:, 0]).astype(int).clip(0, WIDTH - 1)])
        ids.append(idx)
    tracks, offsets = tracks_from_views(ids)
    return DenseScene(gt, times, np.tile(INTRINSICS, (n, 1)), maps, tracks, np.concatenate(uvs), np.concatenate(zs),
                      offsets)


def render_depth_at(world_from_cam: np.ndarray, pixel: np.ndarray) -> float:
    """z-depth at one (fractional) pixel."""
    fx, fy, cx, cy = INTRINSICS
    ray = np.array([[(pixel[0] - cx) / fx, (pixel[1] - cy) / fy, 1.0]])
    dirs = ray @ world_from_cam[:3, :3].T
    origin = world_from_cam[:3, 3]
    t = _ray_box(origin, dirs, *ROOM, inside=True)
    for lo, hi in OBJECTS:
        t = np.minimum(t, _ray_box(origin, dirs, lo, hi, inside=False))
    return float(t[0])
