"""Random indoor scenes: a room with furniture-like boxes and other shapes, materials and lights.

``build_scene`` lays out a room (walls, floor, ceiling), furniture against the walls (cabinets, open
shelves, doors, sofas), furniture in the middle (tables, crates, stools), small objects on top
(balls, vases, boxes, cones, rings), posters and rugs; every object gets a random material for the
texture style. Objects keep clear of the camera path so the camera never enters one. The geometry
goes into an Open3D ``RaycastingScene``; ``SynthScene`` maps its geometry ids back to objects.

World frame: z up, floor at z = 0, room spans [-hx, hx] x [-hy, hy] x [0, hz].
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from .config import SceneConfig
from .textures import Material, hsv_color, random_material

logger = logging.getLogger("syncpose.synth")

WALL_THICKNESS_M = 0.1


@dataclass
class SceneObject:
    """One mesh in the scene.

    vertices: [V x 3] and triangles: [T x 3] in the object frame; rotation [3 x 3] and translation [3]
    give world_from_object; smooth: interpolate vertex normals when shading (curved shapes).
    """

    name: str
    vertices: np.ndarray
    triangles: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    material: Material
    smooth: bool = False
    vertex_normals: np.ndarray | None = None  # [V x 3] object frame, for smooth shading


@dataclass(frozen=True)
class Light:
    """A point light: position [3] (world), intensity, linear RGB tint [3]."""

    position: np.ndarray
    intensity: float
    tint: np.ndarray


class SynthScene:
    """Objects, lights and the raycasting scene built from them.

    Attributes:
        objects: list of ``SceneObject``; ``object_of_geometry[gid]`` is the index of the object a
            raycast geometry id belongs to.
        room: (hx, hy, hz).
        tri_normals: per object [T x 3 x 3] world-frame vertex normals of each triangle (smooth ones)
            or None.
    """

    def __init__(self, objects: list[SceneObject], lights: list[Light], room: tuple[float, float, float]) -> None:
        self.objects = objects
        self.lights = lights
        self.room = room
        self.raycaster = o3d.t.geometry.RaycastingScene()
        self.object_of_geometry: dict[int, int] = {}
        self.tri_normals: list[np.ndarray | None] = []
        for index, obj in enumerate(objects):
            world_vertices = obj.vertices @ obj.rotation.T + obj.translation[None]
            mesh = o3d.t.geometry.TriangleMesh()
            mesh.vertex.positions = o3d.core.Tensor(world_vertices.astype(np.float32))
            mesh.triangle.indices = o3d.core.Tensor(obj.triangles.astype(np.int32))
            gid = int(self.raycaster.add_triangles(mesh))
            self.object_of_geometry[gid] = index
            if obj.smooth and obj.vertex_normals is not None:
                vn = obj.vertex_normals @ obj.rotation.T
                self.tri_normals.append(vn[obj.triangles].astype(np.float32))
            else:
                self.tri_normals.append(None)
        self.geometry_to_object = np.full(max(self.object_of_geometry) + 2, -1, dtype=np.int32)
        for gid, index in self.object_of_geometry.items():
            self.geometry_to_object[gid] = index


# ---------------------------------------------------------------------------------------------
# Meshes (object frame: origin at the bottom centre, z up).


def _legacy_arrays(mesh: o3d.geometry.TriangleMesh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    mesh.compute_vertex_normals()
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.triangles, dtype=np.int64), np.asarray(mesh.vertex_normals)


def box_mesh(size: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box of ``size`` (w, d, h) with its bottom face centred on the origin."""
    w, d, h = size
    v, t, _ = _legacy_arrays(o3d.geometry.TriangleMesh.create_box(w, d, h))
    return v - np.array([w / 2, d / 2, 0.0]), t


def _round_mesh(kind: str, r: float, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if kind == "sphere":
        m = o3d.geometry.TriangleMesh.create_sphere(r, resolution=24)
        v, t, n = _legacy_arrays(m)
        return v + np.array([0, 0, r]), t, n
    if kind == "cylinder":
        m = o3d.geometry.TriangleMesh.create_cylinder(r, h, resolution=32, split=1)
        v, t, n = _legacy_arrays(m)
        return v + np.array([0, 0, h / 2]), t, n
    if kind == "cone":
        m = o3d.geometry.TriangleMesh.create_cone(r, h, resolution=32)
        v, t, n = _legacy_arrays(m)
        return v, t, n
    if kind == "torus":
        m = o3d.geometry.TriangleMesh.create_torus(torus_radius=r, tube_radius=h, radial_resolution=32, tubular_resolution=16)
        v, t, n = _legacy_arrays(m)
        return v + np.array([0, 0, h]), t, n
    raise ValueError(f"unknown shape {kind!r}")


def _yaw(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# ---------------------------------------------------------------------------------------------
# Layout.


class _Layout:
    """Collects objects and rejects placements that come too close to the camera path."""

    def __init__(self, rng: np.random.Generator, config: SceneConfig, room: tuple[float, float, float],
                 path_xy: np.ndarray, camera_min_z: float) -> None:
        self.rng = rng
        self.config = config
        self.room = room
        self.path_xy = path_xy
        self.camera_min_z = camera_min_z
        self.objects: list[SceneObject] = []
        self.footprints: list[tuple[np.ndarray, float, float]] = []  # (centre xy, radius, top z)
        self._seed = 1000

    def material(self, role: str) -> Material:
        """A random material for ``role``; some furniture/objects become very dark or glossy, and large
        surfaces get IR-absorbing patches when the config asks for them."""
        self._seed += 1
        mat = random_material(self.rng, role, self.config.texture_style, self._seed)
        roll = self.rng.uniform()
        if role in ("furniture", "object") and roll < self.config.dark_fraction:
            dark = hsv_color(self.rng.uniform(0, 1), self.rng.uniform(0, 0.3), self.rng.uniform(0.06, 0.14))
            others = tuple(tuple(float(x) for x in 0.5 * np.asarray(c)) for c in mat.colors[1:])
            mat = dataclasses.replace(mat, colors=(dark, *others))
        elif role in ("furniture", "object") and roll < self.config.dark_fraction + self.config.specular_fraction:
            mat = dataclasses.replace(mat, specular=float(self.rng.uniform(0.5, 0.9)), shininess=float(self.rng.uniform(60, 200)))
        if self.config.ir_absorbing > 0 and role in ("wall", "floor", "furniture"):
            mat = dataclasses.replace(mat, ir_absorbing=float(self.config.ir_absorbing))
        return mat

    def clear_of_path(self, centre_xy: np.ndarray, radius: float, top: float) -> bool:
        """Objects stay 0.35 m (tall ones 0.65 m) from the camera path in plan view."""
        if len(self.path_xy) == 0:
            return True
        margin = 0.35 + (0.3 if top > self.camera_min_z - 0.45 else 0.0)
        dist = np.min(np.linalg.norm(self.path_xy - centre_xy[None], axis=1)) - radius
        return bool(dist >= margin)

    def add_box(self, name: str, size: tuple[float, float, float], centre: np.ndarray, yaw: float, material: Material) -> None:
        v, t = box_mesh(size)
        self.objects.append(SceneObject(name, v, t, _yaw(yaw), np.asarray(centre, float), material))

    def add_round(self, name: str, kind: str, r: float, h: float, centre: np.ndarray, material: Material) -> None:
        v, t, n = _round_mesh(kind, r, h)
        self.objects.append(SceneObject(name, v, t, _yaw(float(self.rng.uniform(0, 2 * np.pi))), np.asarray(centre, float),
                                        material, smooth=True, vertex_normals=n))


def _room(layout: _Layout) -> None:
    hx, hy, hz = layout.room
    th = WALL_THICKNESS_M
    walls_same = layout.rng.uniform() < 0.5
    wall_mat = layout.material("wall")
    for i, (cx, cy, w, d) in enumerate([(hx + th / 2, 0.0, th, 2 * hy + 2 * th), (-hx - th / 2, 0.0, th, 2 * hy + 2 * th),
                                        (0.0, hy + th / 2, 2 * hx, th), (0.0, -hy - th / 2, 2 * hx, th)]):
        mat = wall_mat if (walls_same or i % 2 == 0) else layout.material("wall")
        layout.add_box(f"wall{i}", (w, d, hz), np.array([cx, cy, 0.0]), 0.0, mat)
    layout.add_box("floor", (2 * hx + 2 * th, 2 * hy + 2 * th, th), np.array([0.0, 0.0, -th]), 0.0, layout.material("floor"))
    layout.add_box("ceiling", (2 * hx + 2 * th, 2 * hy + 2 * th, th), np.array([0.0, 0.0, hz]), 0.0, layout.material("ceiling"))


def _wall_frame(room: tuple[float, float, float], wall: int, along: float, depth: float) -> tuple[np.ndarray, float]:
    """Centre (xy) and yaw of something ``depth`` deep standing against wall ``wall`` at ``along``."""
    hx, hy, _ = room
    if wall == 0:
        return np.array([hx - depth / 2, along]), np.pi / 2
    if wall == 1:
        return np.array([-hx + depth / 2, along]), -np.pi / 2
    if wall == 2:
        return np.array([along, hy - depth / 2]), np.pi
    return np.array([along, -hy + depth / 2]), 0.0


def _wall_length(room: tuple[float, float, float], wall: int) -> float:
    return 2 * room[1] if wall < 2 else 2 * room[0]


def _wall_furniture(layout: _Layout, count: int) -> list[tuple[np.ndarray, float, float]]:
    """Cabinets, shelves, doors and sofas against the walls; returns tops for small objects."""
    rng, room = layout.rng, layout.room
    used: dict[int, list[tuple[float, float]]] = {w: [] for w in range(4)}
    tops: list[tuple[np.ndarray, float, float]] = []
    for n in range(count):
        for _attempt in range(20):
            wall = int(rng.integers(0, 4))
            kind = str(rng.choice(["cabinet", "cabinet", "shelf", "door", "sofa"]))
            w = {"cabinet": rng.uniform(0.5, 1.4), "shelf": rng.uniform(0.6, 1.2), "door": 0.9, "sofa": rng.uniform(1.4, 2.0)}[kind]
            d = {"cabinet": rng.uniform(0.35, 0.6), "shelf": rng.uniform(0.3, 0.4), "door": 0.04, "sofa": rng.uniform(0.7, 0.85)}[kind]
            h = {"cabinet": rng.uniform(0.5, 1.1), "shelf": rng.uniform(1.5, 2.1), "door": 2.05, "sofa": 0.85}[kind]
            half = _wall_length(room, wall) / 2 - w / 2 - 0.05
            if half <= 0:
                continue
            along = float(rng.uniform(-half, half))
            if any(abs(along - a) < (w + b) / 2 + 0.05 for a, b in used[wall]):
                continue
            centre, yaw = _wall_frame(room, wall, along, d)
            if not layout.clear_of_path(centre, float(np.hypot(w, d) / 2), h):
                continue
            used[wall].append((along, w))
            R = _yaw(yaw)
            base = np.array([centre[0], centre[1], 0.0])
            if kind == "cabinet":
                mat = layout.material("furniture")
                layout.add_box(f"cabinet{n}", (w, d, h), base, yaw, mat)
                top_mat = layout.material("furniture")
                layout.add_box(f"cabinet{n}_top", (w + 0.02, d + 0.02, 0.03), base + np.array([0, 0, h]), yaw, top_mat)
                tops.append((base[:2], min(w, d) / 2 - 0.05, h + 0.03))
            elif kind == "shelf":
                mat = layout.material("furniture")
                t = 0.025
                layout.add_box(f"shelf{n}_back", (w, t, h), base + R @ np.array([0, -d / 2 + t / 2, 0]), yaw, mat)
                for side in (-1, 1):
                    layout.add_box(f"shelf{n}_side", (t, d, h), base + R @ np.array([side * (w / 2 - t / 2), 0, 0]), yaw, mat)
                boards = int(rng.integers(3, 6))
                for k in range(boards + 1):
                    z = k * (h - t) / boards
                    layout.add_box(f"shelf{n}_board{k}", (w, d, t), base + np.array([0, 0, z]), yaw, mat)
                    if k < boards:
                        # a few items per board: boxes (books, files) of random colours
                        x = -w / 2 + t
                        while x < w / 2 - 0.12:
                            bw = float(rng.uniform(0.04, 0.2))
                            bh = float(rng.uniform(0.1, min(0.3, (h - t) / boards - 0.03)))
                            if rng.uniform() < 0.75 and x + bw < w / 2 - t:
                                layout.add_box(f"shelf{n}_item", (bw, d * rng.uniform(0.5, 0.9), bh),
                                               base + R @ np.array([x + bw / 2, 0, z + t]), yaw, layout.material("object"))
                            x += bw + float(rng.uniform(0.0, 0.08))
            elif kind == "door":
                layout.add_box(f"door{n}", (w, d, h), base, yaw, layout.material("furniture"))
            else:  # sofa: seat, back, two arms
                mat = layout.material("rug") if layout.config.texture_style == "rich" else layout.material("furniture")
                layout.add_box(f"sofa{n}_seat", (w, d, 0.45), base, yaw, mat)
                layout.add_box(f"sofa{n}_back", (w, 0.2, h), base + R @ np.array([0, -d / 2 + 0.1, 0]), yaw, mat)
                for side in (-1, 1):
                    layout.add_box(f"sofa{n}_arm", (0.18, d, 0.62), base + R @ np.array([side * (w / 2 - 0.09), 0, 0]), yaw, mat)
            break
    return tops


def _centre_furniture(layout: _Layout, count: int) -> list[tuple[np.ndarray, float, float]]:
    rng, (hx, hy, _) = layout.rng, layout.room
    tops = []
    for n in range(count):
        for _attempt in range(30):
            kind = str(rng.choice(["table", "table", "crate", "stool"]))
            xy = np.array([rng.uniform(-hx + 1.0, hx - 1.0), rng.uniform(-hy + 1.0, hy - 1.0)])
            yaw = float(rng.uniform(0, np.pi))
            if kind == "table":
                w, d, h = rng.uniform(0.7, 1.4), rng.uniform(0.5, 0.9), rng.uniform(0.7, 0.78)
            elif kind == "crate":
                w = d = rng.uniform(0.3, 0.6)
                h = rng.uniform(0.3, 0.7)
            else:
                w = d = rng.uniform(0.3, 0.4)
                h = rng.uniform(0.45, 0.65)
            radius = float(np.hypot(w, d) / 2)
            if not layout.clear_of_path(xy, radius, h):
                continue
            if any(np.linalg.norm(xy - c) < radius + r + 0.1 for c, r, _ in layout.footprints):
                continue
            layout.footprints.append((xy, radius, h))
            base = np.array([xy[0], xy[1], 0.0])
            R = _yaw(yaw)
            if kind == "table":
                mat = layout.material("furniture")
                layout.add_box(f"table{n}_top", (w, d, 0.04), base + np.array([0, 0, h - 0.04]), yaw, mat)
                for sx in (-1, 1):
                    for sy in (-1, 1):
                        leg = base + R @ np.array([sx * (w / 2 - 0.05), sy * (d / 2 - 0.05), 0])
                        layout.add_box(f"table{n}_leg", (0.05, 0.05, h - 0.04), leg, yaw, mat)
                tops.append((xy, min(w, d) / 2 - 0.08, h))
            elif kind == "crate":
                layout.add_box(f"crate{n}", (w, d, h), base, yaw, layout.material("furniture"))
                tops.append((xy, w / 2 - 0.06, h))
            else:
                layout.add_round(f"stool{n}", "cylinder", w / 2, h, base, layout.material("furniture"))
            break
    return tops


def _small_objects(layout: _Layout, count: int, surfaces: list[tuple[np.ndarray, float, float]]) -> None:
    rng, (hx, hy, _) = layout.rng, layout.room
    for n in range(count):
        for _attempt in range(10):
            if surfaces and rng.uniform() < 0.8:
                centre, radius, z = surfaces[int(rng.integers(len(surfaces)))]
                if radius <= 0.02:
                    continue
                ang, rr = rng.uniform(0, 2 * np.pi), radius * np.sqrt(rng.uniform())
                xy = centre + rr * np.array([np.cos(ang), np.sin(ang)])
            else:
                xy = np.array([rng.uniform(-hx + 0.5, hx - 0.5), rng.uniform(-hy + 0.5, hy - 0.5)])
                z = 0.0
            kind = str(rng.choice(["sphere", "cylinder", "cone", "box", "torus"]))
            size = float(rng.uniform(0.05, 0.16))
            top = z + size * 3
            if not layout.clear_of_path(xy, size, top):
                continue
            centre3 = np.array([xy[0], xy[1], z])
            mat = layout.material("object")
            if kind == "box":
                dims = (size * rng.uniform(1, 2.5), size * rng.uniform(1, 2.5), size * rng.uniform(0.5, 2.5))
                layout.add_box(f"item{n}", dims, centre3, float(rng.uniform(0, np.pi)), mat)
            elif kind == "sphere":
                layout.add_round(f"ball{n}", "sphere", size, 0.0, centre3, mat)
            elif kind == "cylinder":
                layout.add_round(f"vase{n}", "cylinder", size * 0.8, size * rng.uniform(1.5, 3.5), centre3, mat)
            elif kind == "cone":
                layout.add_round(f"cone{n}", "cone", size, size * rng.uniform(1.5, 3.0), centre3, mat)
            else:
                layout.add_round(f"ring{n}", "torus", size, size * 0.35, centre3, mat)
            break


def _posters_and_rugs(layout: _Layout, posters: int, rugs: int) -> None:
    rng, room = layout.rng, layout.room
    hx, hy, hz = room
    for n in range(posters):
        wall = int(rng.integers(0, 4))
        w, h = float(rng.uniform(0.4, 1.2)), float(rng.uniform(0.4, 1.0))
        half = _wall_length(room, wall) / 2 - w / 2 - 0.05
        if half <= 0:
            continue
        centre, yaw = _wall_frame(room, wall, float(rng.uniform(-half, half)), 0.01)
        z = float(rng.uniform(1.0, max(1.05, hz - h - 0.3)))
        layout.add_box(f"poster{n}", (w, 0.01, h), np.array([centre[0], centre[1], z]), yaw, layout.material("poster"))
    for n in range(rugs):
        w, d = float(rng.uniform(1.0, 2.0)), float(rng.uniform(0.7, 1.4))
        xy = np.array([rng.uniform(-hx + 1.0, hx - 1.0), rng.uniform(-hy + 1.0, hy - 1.0)])
        # Distinct thicknesses so overlapping rugs never share a top surface (no z-fighting).
        layout.add_box(f"rug{n}", (w, d, 0.006 * (n + 1)), np.array([xy[0], xy[1], 0.0]), float(rng.uniform(0, np.pi)),
                       layout.material("rug"))


def draw_room_size(config: SceneConfig, rng: np.random.Generator) -> tuple[float, float, float]:
    """Half extents (hx, hy) and height hz of a random room."""
    x0, x1, y0, y1, z0, z1 = config.room_size_m
    return float(rng.uniform(x0, x1) / 2), float(rng.uniform(y0, y1) / 2), float(rng.uniform(z0, z1))


def build_scene(config: SceneConfig, room: tuple[float, float, float], path_xy: np.ndarray, camera_min_z: float,
                rng: np.random.Generator) -> SynthScene:
    """A random furnished room.

    Args:
        room: (hx, hy, hz) from ``draw_room_size``.
        path_xy: [P x 2] camera positions (plan view) that objects must keep clear of.
        camera_min_z: the lowest camera height (objects taller than about this keep further away).
    """
    layout = _Layout(rng, config, room, path_xy, camera_min_z)
    _room(layout)
    tops = _wall_furniture(layout, int(rng.integers(config.wall_furniture[0], config.wall_furniture[1] + 1)))
    tops += _centre_furniture(layout, int(rng.integers(config.centre_furniture[0], config.centre_furniture[1] + 1)))
    _small_objects(layout, int(rng.integers(config.small_objects[0], config.small_objects[1] + 1)), tops)
    _posters_and_rugs(layout, int(rng.integers(config.posters[0], config.posters[1] + 1)),
                      int(rng.integers(config.rugs[0], config.rugs[1] + 1)))
    hx, hy, hz = room
    lights = []
    for k in range(max(config.num_lights, 1)):
        pos = np.array([rng.uniform(-0.7, 0.7) * hx, rng.uniform(-0.7, 0.7) * hy, hz - 0.25])
        warm = rng.uniform(-1, 1)
        tint = np.array([1.0 + 0.08 * warm, 1.0, 1.0 - 0.1 * warm])
        lights.append(Light(pos, float(config.light_intensity * rng.uniform(0.7, 1.0)), tint / tint.mean()))
    logger.debug("scene: room %.1f x %.1f x %.1f m, %d objects, %d lights", 2 * hx, 2 * hy, hz, len(layout.objects), len(lights))
    return SynthScene(layout.objects, lights, room)
