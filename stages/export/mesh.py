"""A coloured triangle mesh per sequence: TSDF fusion of the posed RGB-D frames, plus a preview picture.

Fusion uses Open3D's tensor ``VoxelBlockGrid`` (checked with open3d 0.20: it returns a mesh where the
legacy ``ScalableTSDFVolume`` returns an empty one). Memory stays bounded on long sequences: frames are
read one at a time and the number of voxel blocks is capped (``MeshConfig.max_blocks``); a frame whose
new surface would exceed the cap is left out and counted (the log says how many, and which voxel size
would help). Frames whose pose was interpolated (``pose_kind``) are never fused: their pose was not
measured, so their depth would smear the surface.

The preview is an orthographic, z-buffered splat of the mesh vertices, shaded by their normals (Open3D's
offscreen renderer needs EGL or Vulkan, which headless CI machines lack), seen along the cameras' mean
viewing direction so it looks like what the camera saw.
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa

from manifests import atomic_write_bytes
from stages.common import InputError
from stages.common.progress import track

from .config import BYTES_PER_VOXEL, MeshConfig  # defined there so that reading them imports no OpenCV; re-exported
from .inputs import PosedFrames, join_frames_and_poses
from .paths import sequence_dir

logger = logging.getLogger("syncpose.export")

@dataclass
class FusionResult:
    """What :func:`fuse_mesh` made: the legacy Open3D mesh and what went into it."""

    mesh: object  # open3d.geometry.TriangleMesh
    frames_fused: int
    frames_over_budget: int
    blocks: int


def read_image(path: str, flags: int, what: str) -> np.ndarray:
    """cv2.imread that raises InputError naming the file when it is missing or cannot be decoded."""
    image = cv2.imread(path, flags)
    if image is None:
        problem = "does not exist" if not Path(path).exists() else "cannot be decoded (corrupt or not an image)"
        raise InputError(path, f"{what} image {problem}")
    return image


def fusable(posed: PosedFrames, pose_kinds: list[str | None] | None) -> np.ndarray:
    """[N] bool: the posed frames that may be fused (every one whose pose was not interpolated)."""
    if pose_kinds is None:
        return np.ones(len(posed), dtype=bool)
    return np.asarray([kind != "interpolated" for kind in pose_kinds], dtype=bool)


def fuse_mesh(posed: PosedFrames, keep: np.ndarray, config: MeshConfig) -> FusionResult:
    """TSDF-fuse the frames of ``posed`` selected by ``keep`` [N bool] into a coloured triangle mesh.

    Poses are world_from_cam [N x 4 x 4] (OpenCV axes); Open3D's integrate takes the extrinsic
    cam_from_world, so each pose is inverted here. Intrinsics use the ETH3D convention ((0, 0) is the
    centre of the top-left pixel), which is also Open3D's.
    """
    import open3d as o3d
    import open3d.core as o3c

    device = o3c.Device("CPU:0")
    grid = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"), attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)), voxel_size=float(config.voxel_size),
        block_resolution=int(config.block_resolution), block_count=int(config.max_blocks), device=device)
    fused = over_budget = 0
    indices = np.flatnonzero(keep)
    for k in track(indices, f"{posed.sequence}: fusing mesh", total=len(indices)):
        depth_raw = read_image(posed.depth_path[k], cv2.IMREAD_UNCHANGED, "depth")
        if depth_raw.dtype != np.uint16 or depth_raw.ndim != 2:
            raise InputError(posed.depth_path[k], f"depth image must be 16-bit one-channel, got {depth_raw.dtype} "
                             f"with shape {depth_raw.shape}")
        colour = read_image(posed.rgb_path[k], cv2.IMREAD_COLOR, "colour")[:, :, ::-1]  # BGR -> RGB
        if colour.shape[:2] != depth_raw.shape:
            colour = cv2.resize(colour, (depth_raw.shape[1], depth_raw.shape[0]), interpolation=cv2.INTER_AREA)
        depth = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(depth_raw)))
        image = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(colour, dtype=np.uint8)))
        intrinsic = o3c.Tensor(np.array([[posed.fx[k], 0, posed.cx[k]], [0, posed.fy[k], posed.cy[k]], [0, 0, 1]]),
                               o3c.float64)
        extrinsic = o3c.Tensor(np.linalg.inv(posed.world_from_cam[k]), o3c.float64)  # cam_from_world
        scale = float(posed.depth_scale[k])
        blocks = grid.compute_unique_block_coordinates(depth, intrinsic, extrinsic, scale, config.depth_max_m,
                                                       config.trunc_voxels)
        if blocks.shape[0] == 0:
            continue
        _, found = grid.hashmap().find(blocks)
        new = int(blocks.shape[0] - found.to(o3c.int64).sum().item())
        if grid.hashmap().size() + new > config.max_blocks:
            over_budget += 1
            continue
        grid.integrate(blocks, depth, image, intrinsic, extrinsic, scale, config.depth_max_m, config.trunc_voxels)
        fused += 1
    if over_budget:
        logger.warning("%s: %d of %d frames were left out of the mesh: their new surface would pass the cap of "
                       "%d voxel blocks (~%.1f GB); a larger --voxel covers more space in the same memory",
                       posed.sequence, over_budget, len(indices), config.max_blocks, config.max_bytes / 1e9)
    if fused == 0:  # nothing integrated: Open3D cannot extract from an empty grid
        return FusionResult(o3d.geometry.TriangleMesh(), 0, over_budget, 0)
    mesh = canonical_order(grid.extract_triangle_mesh(weight_threshold=config.weight_threshold).to_legacy())
    if mesh.has_vertex_colors():
        colours = np.asarray(mesh.vertex_colors)
        if colours.size:
            if colours.max() > 1.5:  # fused from uint8 images: 0..255
                colours = colours / 255.0
            mesh.vertex_colors = o3d.utility.Vector3dVector(np.clip(colours, 0.0, 1.0))
    return FusionResult(mesh, fused, over_budget, int(grid.hashmap().size()))


def canonical_order(mesh: object) -> object:
    """The same mesh with its vertices sorted by position (then colour) and its triangles sorted, each
    rotated to start at its smallest index (orientation kept).

    Open3D extracts the voxel blocks in hash-map order, which differs between runs (and processes), so
    without this the same fusion writes a PLY with the same surface in another order; a rerun after a
    kill must write the same bytes.
    """
    import open3d as o3d

    vertices = np.asarray(mesh.vertices)  # [V x 3]
    triangles = np.asarray(mesh.triangles)  # [T x 3]
    if len(vertices) == 0:
        return mesh
    colours = np.asarray(mesh.vertex_colors) if mesh.has_vertex_colors() else np.zeros_like(vertices)
    keys = np.concatenate([vertices, colours], axis=1)
    order = np.lexsort(keys.T[::-1])  # first column is the primary key
    rank = np.empty(len(order), np.int64)
    rank[order] = np.arange(len(order))
    tri = rank[triangles]
    shift = np.argmin(tri, axis=1)  # rotate (a, b, c) -> (min, next, next): same orientation
    rows = np.arange(len(tri))[:, None]
    tri = tri[rows, (shift[:, None] + np.arange(3)[None]) % 3]
    tri = tri[np.lexsort(tri.T[::-1])]
    out = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices[order]), o3d.utility.Vector3iVector(tri))
    if mesh.has_vertex_colors():
        out.vertex_colors = o3d.utility.Vector3dVector(colours[order])
    return out


def view_axes(world_from_cam: np.ndarray) -> np.ndarray:
    """[3 x 3] rows: image right, image down, viewing direction, from the mean camera axes of [N x 4 x 4]."""
    forward = world_from_cam[:, :3, 2].mean(axis=0)
    down = world_from_cam[:, :3, 1].mean(axis=0)
    forward = forward / (np.linalg.norm(forward) or 1.0)
    down = down - forward * float(down @ forward)
    if np.linalg.norm(down) < 1e-9:  # cameras looking every which way: any perpendicular will do
        down = np.cross(forward, [1.0, 0.0, 0.0] if abs(forward[0]) < 0.9 else [0.0, 1.0, 0.0])
    down = down / np.linalg.norm(down)
    right = np.cross(down, forward)
    return np.stack([right, down, forward])


def render_preview(vertices: np.ndarray, colours: np.ndarray, world_from_cam: np.ndarray, size: int = 640,
                   title: str | None = None, normals: np.ndarray | None = None, voxel: float = 0.01) -> bytes:
    """PNG bytes of an orthographic z-buffered splat of mesh ``vertices`` [V x 3] with ``colours`` [V x 3]
    (0-1) and optional ``normals`` [V x 3] (shading), seen along the cameras' mean viewing direction; the
    camera path of ``world_from_cam`` [N x 4 x 4] drawn in red."""
    axes = view_axes(world_from_cam)
    centre = vertices.mean(axis=0) if len(vertices) else world_from_cam[:, :3, 3].mean(axis=0)
    v = (vertices - centre) @ axes.T
    cams = (world_from_cam[:, :3, 3] - centre) @ axes.T
    top = 28 if title else 0
    canvas = np.full((size + top, size, 3), 255, dtype=np.uint8)
    if len(v):
        lo, hi = np.percentile(v[:, :2], [0.5, 99.5], axis=0)
        span = float(max(hi - lo)) or 1.0
        scale = 0.92 * size / span
        mid = (lo + hi) / 2
        px = ((v[:, :2] - mid) * scale + size / 2).round().astype(np.int64)
        shade = np.ones(len(v))
        if normals is not None and len(normals) == len(v):
            shade = 0.55 + 0.45 * np.abs(normals @ axes[2])
        rgb = (np.clip(colours * shade[:, None], 0, 1) * 255).astype(np.uint8)[:, ::-1]  # RGB -> BGR for cv2
        order = np.argsort(-v[:, 2])  # far first, so nearer vertices overwrite them
        radius = max(1, int(np.ceil(voxel * scale * 0.5)))  # a vertex covers about one voxel
        image = canvas[top:]
        filled = np.zeros((size, size), dtype=np.uint8)
        for dy in range(-radius + 1, radius):
            for dx in range(-radius + 1, radius):
                x, y = px[order, 0] + dx, px[order, 1] + dy
                ok = (x >= 0) & (x < size) & (y >= 0) & (y < size)
                image[y[ok], x[ok]] = rgb[order][ok]
                filled[y[ok], x[ok]] = 1
        # Pinholes between splats (a pixel with surface all around) take the mean colour of their neighbours.
        closed = cv2.morphologyEx(filled, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
        holes = (closed > 0) & (filled == 0)
        if holes.any():
            weight = cv2.blur(filled.astype(np.float32), (5, 5))
            blurred = cv2.blur(image.astype(np.float32) * filled[:, :, None], (5, 5))
            mean = blurred / np.maximum(weight, 1e-6)[:, :, None]
            image[holes] = np.clip(mean[holes], 0, 255).astype(np.uint8)
        path = ((cams[:, :2] - mid) * scale + size / 2).round().astype(np.int32)
        if len(path) > 1:
            cv2.polylines(image, [path.reshape(-1, 1, 2)], False, (40, 40, 200), 2, cv2.LINE_AA)
        cv2.circle(image, tuple(int(c) for c in path[0]), 4, (0, 0, 0), -1, cv2.LINE_AA)
    if title:
        cv2.putText(canvas, title, (8, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (30, 30, 30), 1, cv2.LINE_AA)
    ok, data = cv2.imencode(".png", canvas, [cv2.IMWRITE_PNG_COMPRESSION, 6])
    if not ok:
        raise ValueError("could not encode the mesh preview")
    return data.tobytes()


def _write_ply(mesh: object, path: Path) -> Path:
    """Write the mesh as binary PLY atomically (a killed write leaves only a ``.*.tmp`` folder)."""
    import open3d as o3d

    path.parent.mkdir(parents=True, exist_ok=True)
    scratch = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        tmp = scratch / path.name
        if not o3d.io.write_triangle_mesh(str(tmp), mesh, write_ascii=False, compressed=False,
                                          write_vertex_colors=True):
            raise OSError(f"{path}: Open3D could not write the mesh")
        with open(tmp, "rb") as handle:
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return path


def mesh_paths(out_dir: Path, sequence: str) -> tuple[Path, Path]:
    """(``<out>/<seq>.ply``, ``<out>/<seq>_preview.png``)."""
    sequence_dir(out_dir, sequence)  # validates the name
    return Path(out_dir) / f"{sequence}.ply", Path(out_dir) / f"{sequence}_preview.png"


def write_mesh(frames: pa.Table, poses: pa.Table, out_dir: Path, config: MeshConfig | None = None) -> list[Path]:
    """Fuse one sequence into ``out_dir/<seq>.ply`` and draw ``out_dir/<seq>_preview.png``; returns both.

    Raises:
        ValueError: no frame with a measured (non-interpolated) pose, or a fusion that made no surface.
    """
    config = config or MeshConfig()
    kinds_by_frame: dict[int, str | None] = {}
    if "pose_kind" in poses.column_names:
        kinds_by_frame = dict(zip(poses.column("frame_index").to_pylist(), poses.column("pose_kind").to_pylist()))
    posed = join_frames_and_poses(frames, poses)
    kinds = [kinds_by_frame.get(int(i)) for i in posed.frame_index] if kinds_by_frame else None
    keep = fusable(posed, kinds)
    if not keep.any():
        raise ValueError(f"{posed.sequence}: every one of its {len(posed)} poses is interpolated; no measured "
                         "pose to fuse a mesh from")
    skipped = int((~keep).sum())
    result = fuse_mesh(posed, keep, config)
    mesh = result.mesh
    if len(mesh.triangles) == 0:
        raise ValueError(f"{posed.sequence}: TSDF fusion of {result.frames_fused} frames made no surface "
                         f"(voxel {config.voxel_size} m, depth up to {config.depth_max_m} m): check the depth images")
    ply, preview = mesh_paths(out_dir, posed.sequence)
    _write_ply(mesh, ply)
    mesh.compute_vertex_normals()
    vertices, colours = np.asarray(mesh.vertices), np.asarray(mesh.vertex_colors)
    if len(colours) != len(vertices):
        colours = np.full_like(vertices, 0.6)
    title = (f"{posed.sequence}: {len(vertices):,} vertices, {result.frames_fused} frames fused, "
             f"voxel {config.voxel_size * 100:g} cm")
    atomic_write_bytes(preview, render_preview(vertices, colours, posed.world_from_cam[keep], config.preview_size,
                                               title, np.asarray(mesh.vertex_normals), config.voxel_size))
    logger.info("%s: mesh with %d vertices and %d triangles from %d frames (%d interpolated left out, %d over the "
                "block cap; %d blocks) -> %s", posed.sequence, len(vertices), len(mesh.triangles),
                result.frames_fused, skipped, result.frames_over_budget, result.blocks, ply)
    return [ply, preview]


def chamfer_distance(a: np.ndarray, b: np.ndarray, max_points: int = 200_000, seed: int = 0) -> float:
    """Symmetric Chamfer distance (metres) between point sets [A x 3] and [B x 3]: the mean of the two mean
    nearest-neighbour distances (each set thinned to ``max_points`` seeded random points first)."""
    from scipy.spatial import cKDTree

    if not len(a) or not len(b):
        raise ValueError("chamfer distance of an empty point set")
    rng = np.random.default_rng(seed)
    a = a[rng.choice(len(a), max_points, replace=False)] if len(a) > max_points else a
    b = b[rng.choice(len(b), max_points, replace=False)] if len(b) > max_points else b
    d_ab, _ = cKDTree(b).query(a)
    d_ba, _ = cKDTree(a).query(b)
    return float((d_ab.mean() + d_ba.mean()) / 2.0)
