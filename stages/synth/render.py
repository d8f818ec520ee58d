"""Ray casting and shading of one view of a ``SynthScene`` (Open3D ``RaycastingScene`` on CPU).

Rays go exactly through pixel centres in the ETH3D convention: the ray of integer pixel (u, v) is
K^-1 [u, v, 1] (so pixel (0, 0) is the centre of the top-left pixel). The camera-frame direction has
z = 1, so the ray parameter of the hit *is* the z-depth. Shading: per-object procedural albedo,
Lambertian point lights with distance falloff and optional ray-traced shadows, Blinn-Phong highlights,
constant ambient.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from .scene import SynthScene
from .textures import absorbing_mask, planar_coordinates, shade_albedo

LIGHT_FALLOFF_M = 3.0  # irradiance ~ 1 / (1 + (d / LIGHT_FALLOFF_M)^2)
SHADOW_BIAS_M = 2e-3


@dataclass
class RenderedFrame:
    """What the renderer knows about one view; image-shaped [H x W (x C)] arrays.

    depth: float32 z-depth in metres (0 where a ray hits nothing); radiance: linear RGB before the
    camera model; albedo: linear RGB; normal: world-frame unit normals facing the camera; points: world
    hit points; cos_incidence: |cos| of the angle between ray and surface normal; highlight: specular
    radiance; absorbing: bool, inside IR-absorbing patches; object_index: int32 (-1 = no hit).
    """

    depth: np.ndarray
    radiance: np.ndarray
    albedo: np.ndarray
    normal: np.ndarray
    points: np.ndarray
    cos_incidence: np.ndarray
    highlight: np.ndarray
    absorbing: np.ndarray
    object_index: np.ndarray


def pixel_rays(intrinsics: tuple[float, float, float, float], width: int, height: int) -> np.ndarray:
    """Camera-frame ray directions [H x W x 3] = K^-1 [u, v, 1] for integer pixel centres (z = 1)."""
    fx, fy, cx, cy = intrinsics
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    return np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1)


class Renderer:
    """Renders views of one scene at one resolution.

    Args:
        intrinsics: (fx, fy, cx, cy), ETH3D pixel convention.
        shadows: cast shadow rays towards every light.
        ambient: constant ambient irradiance.
    """

    def __init__(self, scene: SynthScene, intrinsics: tuple[float, float, float, float], width: int, height: int,
                 shadows: bool = True, ambient: float = 0.25) -> None:
        self.scene = scene
        self.intrinsics = intrinsics
        self.width, self.height = width, height
        self.shadows = shadows
        self.ambient = ambient
        self.rays_cam = pixel_rays(intrinsics, width, height).reshape(-1, 3).astype(np.float32)

    def cast(self, world_from_cam: np.ndarray) -> dict[str, np.ndarray]:
        """Raw hits for a pose [4 x 4], or one pose per image row [H x 4 x 4] (a rolling shutter):
        t_hit (= z-depth), geometry_ids, primitive_ids, primitive_uvs, primitive_normals, plus the world
        ray directions ``dirs`` and origins ``origins`` [H*W x 3] (float32)."""
        rays = np.empty((len(self.rays_cam), 6), dtype=np.float32)
        if world_from_cam.ndim == 3:
            if world_from_cam.shape != (self.height, 4, 4):
                raise ValueError(f"per-row poses must be [{self.height} x 4 x 4], got {world_from_cam.shape}")
            R = world_from_cam[:, :3, :3].astype(np.float32)
            cam = self.rays_cam.reshape(self.height, self.width, 3)
            rays[:, :3] = np.repeat(world_from_cam[:, :3, 3].astype(np.float32), self.width, axis=0)
            rays[:, 3:] = np.einsum("hij,hwj->hwi", R, cam).reshape(-1, 3)
        else:
            R = world_from_cam[:3, :3].astype(np.float32)
            rays[:, :3] = world_from_cam[:3, 3].astype(np.float32)
            rays[:, 3:] = rotate(R, self.rays_cam)
        hits = self.scene.raycaster.cast_rays(o3d.core.Tensor.from_numpy(rays))
        out = {k: v.numpy() for k, v in hits.items()}
        out["dirs"] = rays[:, 3:]
        out["origins"] = rays[:, :3]
        return out

    def render(self, world_from_cam: np.ndarray, light_scale: np.ndarray | None = None) -> RenderedFrame:
        """Render the view of camera ``world_from_cam`` [4 x 4] with lights scaled by ``light_scale`` [L].

        ``world_from_cam`` may also be [H x 4 x 4], one pose per image row (a rolling-shutter image); the
        depth is then each pixel's z-depth in its own row's camera.
        """
        H, W = self.height, self.width
        n_pix = H * W
        hits = self.cast(world_from_cam)
        t_hit = hits["t_hit"]
        valid = np.isfinite(t_hit)
        all_valid = bool(valid.all())
        idx = np.arange(n_pix) if all_valid else np.flatnonzero(valid)
        pick = (lambda a: a) if all_valid else (lambda a: a[idx])
        obj = np.full(n_pix, -1, dtype=np.int32)
        gid = hits["geometry_ids"].astype(np.int64)
        obj[idx] = self.scene.geometry_to_object[pick(gid)]
        dirs = pick(hits["dirs"])
        depth = pick(t_hit)
        if world_from_cam.ndim == 3:
            points = pick(hits["origins"]) + depth[:, None] * dirs
        else:
            origin = world_from_cam[:3, 3].astype(np.float32)
            points = origin[None] + depth[:, None] * dirs
        ray_unit = dirs / np.sqrt(_dot(dirs, dirs))[:, None]
        face_n = pick(hits["primitive_normals"]).astype(np.float32)
        face_n *= -np.sign(_dot(face_n, ray_unit) + 1e-12)[:, None]  # face the camera
        normal = face_n.copy()
        fx = self.intrinsics[0]
        cos_face = np.abs(_dot(face_n, ray_unit))
        footprint = (depth / fx / np.maximum(cos_face, 0.2)).astype(np.float32)
        albedo = np.zeros((len(idx), 3), dtype=np.float32)
        specular = np.zeros(len(idx), dtype=np.float32)
        shininess = np.ones(len(idx), dtype=np.float32)
        absorbing = np.zeros(len(idx), dtype=bool)
        obj_hit = obj[idx]
        order = np.argsort(obj_hit, kind="stable")
        bounds = np.flatnonzero(np.diff(obj_hit[order])) + 1
        prim = pick(hits["primitive_ids"])
        uvs = pick(hits["primitive_uvs"])
        for group in np.split(order, bounds):
            if len(group) == 0:
                continue
            o = int(obj_hit[group[0]])
            so = self.scene.objects[o]
            rot = so.rotation.astype(np.float32)
            local_p = rotate(rot.T, points[group] - so.translation.astype(np.float32)[None])
            local_n = rotate(rot.T, face_n[group])
            a, b = planar_coordinates(local_p, local_n)
            albedo[group] = shade_albedo(so.material, a, b, footprint[group])
            specular[group] = so.material.specular
            shininess[group] = so.material.shininess
            if so.material.ir_absorbing > 0:
                absorbing[group] = absorbing_mask(so.material, a, b, footprint[group])
            tri_n = self.scene.tri_normals[o]
            if tri_n is not None:
                u, v = uvs[group, 0:1], uvs[group, 1:2]
                tn = tri_n[prim[group]]
                smooth = (1 - u - v) * tn[:, 0] + u * tn[:, 1] + v * tn[:, 2]
                smooth /= np.maximum(np.sqrt(_dot(smooth, smooth)), 1e-12)[:, None]
                side = _dot(smooth, face_n[group])
                smooth *= np.sign(side + 1e-12)[:, None]
                ok = np.abs(side) > 0.7  # keep creases (cylinder rims) sharp
                normal[group[ok]] = smooth[ok]
        view = -ray_unit
        scale = np.ones(len(self.scene.lights)) if light_scale is None else np.asarray(light_scale, dtype=np.float64)
        irradiance = np.full((len(idx), 3), self.ambient, dtype=np.float32)
        highlight = np.zeros(len(idx), dtype=np.float32)
        glossy = specular > 0
        for light, s in zip(self.scene.lights, scale):
            if s <= 0:
                continue
            to_light = light.position.astype(np.float32)[None] - points
            dist = np.sqrt(_dot(to_light, to_light))
            l_dir = to_light / np.maximum(dist, 1e-9)[:, None]
            ndl = _dot(normal, l_dir)
            lit = ndl > 0
            if self.shadows and np.any(lit):
                sub = np.flatnonzero(lit)
                rays = np.empty((len(sub), 6), dtype=np.float32)
                rays[:, :3] = points[sub] + face_n[sub] * SHADOW_BIAS_M
                rays[:, 3:] = to_light[sub] - face_n[sub] * SHADOW_BIAS_M
                occluded = self.scene.raycaster.test_occlusions(o3d.core.Tensor.from_numpy(rays), tnear=0.0, tfar=0.999).numpy()
                lit[sub[occluded.astype(bool)]] = False
            power = (np.float32(s * light.intensity) / (1.0 + (dist * np.float32(1 / LIGHT_FALLOFF_M)) ** 2)) * lit
            irradiance += (power * np.maximum(ndl, 0.0))[:, None] * light.tint.astype(np.float32)[None]
            g = np.flatnonzero(glossy & lit)
            if len(g):
                half = l_dir[g] + view[g]
                half /= np.maximum(np.sqrt(_dot(half, half)), 1e-9)[:, None]
                ndh = np.clip(_dot(normal[g], half), 0.0, 1.0)
                highlight[g] += power[g] * specular[g] * ndh ** shininess[g]
        radiance = albedo * irradiance + highlight[:, None]

        def image(values: np.ndarray, fill: float, dtype: type) -> np.ndarray:
            if all_valid:
                return values.astype(dtype, copy=False).reshape((H, W) + values.shape[1:])
            full = np.full((n_pix,) + values.shape[1:], fill, dtype=dtype)
            full[idx] = values
            return full.reshape((H, W) + values.shape[1:])

        return RenderedFrame(
            depth=image(depth, 0.0, np.float32),
            radiance=image(radiance, 0.0, np.float32),
            albedo=image(albedo, 0.0, np.float32),
            normal=image(normal, 0.0, np.float32),
            points=image(points, 0.0, np.float32),
            cos_incidence=image(np.abs(_dot(normal, ray_unit)), 0.0, np.float32),
            highlight=image(highlight, 0.0, np.float32),
            absorbing=image(absorbing, False, bool),
            object_index=obj.reshape(H, W),
        )


def rotate(R: np.ndarray, x: np.ndarray) -> np.ndarray:
    """R [3 x 3] applied to row vectors x [N x 3] (= x @ R.T; numpy's matmul is slow for 3-wide operands)."""
    R = R.astype(x.dtype, copy=False)
    return x[:, 0:1] * R[:, 0] + x[:, 1:2] * R[:, 1] + x[:, 2:3] * R[:, 2]


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot products of [N x 3] arrays -> [N]."""
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]
