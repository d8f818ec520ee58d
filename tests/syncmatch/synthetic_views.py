"""A tiny analytic RGB-D renderer for tests: textured rectangles, exact depth, known poses.

Scene: a floor, a back wall, a side wall and a box, each with its own smooth random colour
texture (two octaves of bilinear value noise in the plane's own metric coordinates), rendered by
ray-rectangle intersection in numpy. World frame: OpenCV-like (y down), camera 0 near the origin
looking along +z.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Rectangle:
    origin: np.ndarray  # [3] corner
    axis_u: np.ndarray  # [3] unit
    axis_v: np.ndarray  # [3] unit, orthogonal to axis_u
    size: tuple[float, float]  # metres along u, v
    texture: np.ndarray  # [Gu x Gv x 3] noise grid (cell = texture_cell metres)


@dataclass
class SyntheticClip:
    """images: [N x 3 x H x W] float32 in [0, 1]; depth: [N x H x W] float32 metres (0 = no hit);
    intrinsics: [N x 3 x 3]; world_from_cam: [N x 4 x 4] float64 (view 0 = identity)."""

    images: np.ndarray
    depth: np.ndarray
    intrinsics: np.ndarray
    world_from_cam: np.ndarray


TEXTURE_CELL = 0.1  # metres per noise cell (fine octave)


def _value_noise(grid: np.ndarray, u: np.ndarray, v: np.ndarray, cell: float) -> np.ndarray:
    """Bilinear interpolation of a noise grid at metric plane coordinates. -> [M x 3]"""
    gu, gv = (u / cell), (v / cell)
    i0 = np.clip(np.floor(gu).astype(int), 0, grid.shape[0] - 2)
    j0 = np.clip(np.floor(gv).astype(int), 0, grid.shape[1] - 2)
    fu = np.clip(gu - i0, 0, 1)[:, None]
    fv = np.clip(gv - j0, 0, 1)[:, None]
    return ((1 - fu) * (1 - fv) * grid[i0, j0] + fu * (1 - fv) * grid[i0 + 1, j0]
            + (1 - fu) * fv * grid[i0, j0 + 1] + fu * fv * grid[i0 + 1, j0 + 1])


def _rect(rng: np.random.Generator, origin, axis_u, axis_v, size) -> Rectangle:
    cells = (int(size[0] / TEXTURE_CELL) + 2, int(size[1] / TEXTURE_CELL) + 2)
    return Rectangle(np.array(origin, float), np.array(axis_u, float), np.array(axis_v, float), size,
                     rng.random((*cells, 3)))


def make_scene(rng: np.random.Generator) -> list[Rectangle]:
    x, y, z = np.eye(3)
    return [
        _rect(rng, (-3, 1.2, 0), x, z, (6, 6)),  # floor (y = 1.2, below the cameras)
        _rect(rng, (-3, -2, 4.5), x, y, (6, 3.2)),  # back wall
        _rect(rng, (-2.2, -2, 0), z, y, (4.5, 3.2)),  # left wall
        _rect(rng, (-0.5, 0.2, 2.5), x, y, (1.0, 1.0)),  # box front
        _rect(rng, (-0.5, 0.2, 2.5), x, z, (1.0, 0.8)),  # box top
        _rect(rng, (0.5, 0.2, 2.5), z, y, (0.8, 1.0)),  # box right side
    ]


def look_at(position: np.ndarray, target: np.ndarray) -> np.ndarray:
    """world_from_cam with OpenCV axes, world y down. -> [4 x 4]"""
    z_axis = target - position
    z_axis /= np.linalg.norm(z_axis)
    x_axis = np.cross(np.array([0.0, 1.0, 0.0]), z_axis)
    x_axis /= np.linalg.norm(x_axis)
    y_axis = np.cross(z_axis, x_axis)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x_axis, y_axis, z_axis], axis=1)
    pose[:3, 3] = position
    return pose


def render(scene: list[Rectangle], world_from_cam: np.ndarray, k: np.ndarray, height: int, width: int):
    """-> (rgb [H x W x 3] in [0, 1], z-depth [H x W], 0 where no surface)"""
    v, u = np.mgrid[0:height, 0:width].astype(float)
    rays_cam = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
    rot, origin = world_from_cam[:3, :3], world_from_cam[:3, 3]
    rays = rays_cam @ rot.T  # z-depth = ray parameter because rays_cam has z = 1
    best = np.full(len(rays), np.inf)
    color = np.zeros((len(rays), 3))
    for rect in scene:
        normal = np.cross(rect.axis_u, rect.axis_v)
        denom = rays @ normal
        with np.errstate(divide="ignore", invalid="ignore"):
            s = ((rect.origin - origin) @ normal) / denom
        hit = origin + s[:, None] * rays
        pu = (hit - rect.origin) @ rect.axis_u
        pv = (hit - rect.origin) @ rect.axis_v
        ok = (np.abs(denom) > 1e-9) & (s > 1e-3) & (s < best) & (pu >= 0) & (pu <= rect.size[0]) & (pv >= 0) & (pv <= rect.size[1])
        best = np.where(ok, s, best)
        coarse = _value_noise(rect.texture[::4, ::4], pu[ok], pv[ok], 4 * TEXTURE_CELL)
        fine = _value_noise(rect.texture, pu[ok], pv[ok], TEXTURE_CELL)
        color[ok] = 0.6 * coarse + 0.4 * fine
    depth = np.where(np.isfinite(best), best, 0.0)
    return color.reshape(height, width, 3), depth.reshape(height, width)


def make_clip(num_views: int = 6, height: int = 120, width: int = 160, seed: int = 0,
              step: float = 0.08) -> SyntheticClip:
    """A short clip: the camera slides right and forward while looking at the box."""
    rng = np.random.default_rng(seed)
    scene = make_scene(rng)
    focal = 0.9 * width
    k = np.array([[focal, 0, (width - 1) / 2], [0, focal, (height - 1) / 2], [0, 0, 1]])
    poses, images, depths = [], [], []
    for index in range(num_views):
        position = np.array([-0.3 + step * index, -0.1 + 0.02 * index, 0.2 + 0.5 * step * index])
        target = np.array([0.1 * np.sin(index), 0.5, 3.0])
        pose = look_at(position, target)
        rgb, depth = render(scene, pose, k, height, width)
        poses.append(pose)
        images.append(rgb.transpose(2, 0, 1))
        depths.append(depth)
    poses = np.stack(poses)
    poses = np.linalg.inv(poses[0]) @ poses  # view 0 is the world
    return SyntheticClip(np.stack(images).astype(np.float32), np.stack(depths).astype(np.float32),
                         np.repeat(k[None], num_views, 0), poses)
