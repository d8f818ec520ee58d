"""A second chance from geometry for close pairs the features could not register.

Blank, blurred or texture-poor frames give too few or inconsistent feature matches, but their depth maps
still hold the scene. For a rejected pair at most ``max_gap`` frames apart, the two depth maps are lifted,
voxel-downsampled and aligned by point-to-plane ICP (coarse to fine, robust weights), started from the
identity (neighbouring video frames) and from the features' own best hypothesis when they had one.

Fitness alone accepts wrong poses indoors: when a floor or a wall holds most of the points, any pose
that aligns that plane fits well, and a view of one flat face leaves directions free. So an alignment is
accepted only when

- enough of its inliers lie off the target's dominant plane (support from other structure),
- the problem is well-conditioned: the point-to-plane information matrix has no near-free direction in
  rotation or in translation (each block's smallest eigenvalue against its largest),
- it agrees with the appearance matches there are: it must explain at least half as many of them as the
  features' best hypothesis did,

and it enters synchronization with a lower confidence than feature pairs. The pair record says
``method = "geometric"``. Everything is numpy/scipy with seeded choices, so results are reproducible.
"""

from __future__ import annotations

import dataclasses
import logging
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from scipy.spatial import cKDTree

import syncmatch
from stages.common.cpus import cpu_budget
from stages.common.feature_store import FeatureStore
from stages.common.progress import track
from stages.common.registration import PairRegistration, RegistrationConfig
from stages.common.rgbd import Camera, depth_grid, load_depth

from .config import GeometricConfig  # defined there (no torch, scipy); re-exported

log = logging.getLogger("syncpose.match")


@dataclass
class Cloud:
    points: np.ndarray  # [P x 3] camera frame, finest level
    normals: np.ndarray  # [P x 3]
    levels: list[tuple[np.ndarray, np.ndarray, cKDTree]]  # (points, normals, tree) per voxel size


def _voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """[P x 3] -> the mean point of each occupied voxel, in voxel order (deterministic)."""
    if len(points) == 0:
        return points
    keys = np.floor(points / voxel).astype(np.int64)
    keys -= keys.min(axis=0)
    extent = keys.max(axis=0) + 1
    flat = (keys[:, 0] * extent[1] + keys[:, 1]) * extent[2] + keys[:, 2]  # x-major: lexicographic order
    _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    sums = np.stack([np.bincount(inverse, weights=points[:, c], minlength=len(counts)) for c in range(3)], axis=1)
    return sums / counts[:, None]


def _normals(points: np.ndarray, tree: cKDTree, k: int) -> np.ndarray:
    """PCA normals [P x 3] from the k nearest neighbours, pointing towards the camera (origin)."""
    k = min(k, len(points))
    _, idx = tree.query(points, k=k)
    nb = points[idx.reshape(len(points), k)]
    centred = nb - nb.mean(axis=1, keepdims=True)
    _, vectors = np.linalg.eigh(np.einsum("pki,pkj->pij", centred, centred))
    normals = vectors[:, :, 0]
    flip = np.einsum("pi,pi->p", normals, points) > 0
    normals[flip] *= -1
    return normals


def make_cloud(depth: np.ndarray, camera: Camera, config: GeometricConfig) -> Cloud | None:
    """The frame's depth as a multi-level cloud with normals; None when too little depth is valid.

    depth: [H x W] metres (0 = invalid)."""
    pixels, z = depth_grid(depth, config.max_pixels)
    ok = (z > config.min_depth_m) & (z < config.max_depth_m)
    if ok.sum() < config.min_points:
        return None
    return cloud_from_points(camera.lift(camera.undistort_pixels(pixels[ok]), z[ok]), config)


def cloud_from_points(points: np.ndarray, config: GeometricConfig) -> Cloud | None:
    """Camera-frame points [P x 3] as a multi-level cloud with normals; None when too few remain."""
    levels = []
    for voxel in config.voxels_m:
        pts = _voxel_downsample(points, voxel)
        if len(pts) < 20:
            return None
        tree = cKDTree(pts)
        levels.append((pts, _normals(pts, tree, config.normal_neighbours), tree))
    if len(levels[-1][0]) < config.min_points:
        return None
    return Cloud(levels[-1][0], levels[-1][1], levels)


def _se3_exp(xi: np.ndarray) -> np.ndarray:
    """[6] (rotation vector, translation) -> [4 x 4] (first-order translation, exact rotation)."""
    w, v = xi[:3], xi[3:]
    theta = np.linalg.norm(w)
    k = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    if theta < 1e-12:
        rot = np.eye(3) + k
    else:
        rot = np.eye(3) + np.sin(theta) / theta * k + (1 - np.cos(theta)) / theta**2 * (k @ k)
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = v
    return out


def _icp(source: Cloud, target: Cloud, init: np.ndarray, config: GeometricConfig) -> np.ndarray:
    """Point-to-plane ICP, coarse to fine, Tukey-weighted: target_from_source [4 x 4]."""
    transform = init.copy()
    for (src, _, _), (tgt, tgt_n, tree), voxel in zip(source.levels, target.levels, config.voxels_m):
        cutoff = 2.0 * voxel
        src = src[::max(1, int(np.ceil(len(src) / config.max_icp_points)))]  # a regular subset: ICP cost bounded
        for _ in range(config.iterations):
            moved = src @ transform[:3, :3].T + transform[:3, 3]
            dist, idx = tree.query(moved, distance_upper_bound=cutoff)
            close = np.isfinite(dist)
            if close.sum() < 6:
                break
            p, q, n = moved[close], tgt[idx[close]], tgt_n[idx[close]]
            r = np.einsum("pi,pi->p", p - q, n)
            w = np.clip(1.0 - (r / cutoff) ** 2, 0.0, None) ** 2  # Tukey biweight
            jac = np.concatenate([np.cross(p, n), n], axis=1)
            hess = (jac * w[:, None]).T @ jac + 1e-9 * np.eye(6)
            step = -np.linalg.solve(hess, (jac * w[:, None]).T @ r)
            transform = _se3_exp(step) @ transform
            if np.linalg.norm(step) < config.converged_step:
                break
    return transform


def _dominant_plane(points: np.ndarray, distance: float, rng: np.random.Generator, trials: int = 200
                    ) -> tuple[np.ndarray, float]:
    """RANSAC plane (unit normal [3], offset) holding the most points of [P x 3]."""
    best = (np.array([0.0, 0.0, 1.0]), 0.0)
    best_count = -1
    for _ in range(trials):
        a, b, c = points[rng.choice(len(points), 3, replace=False)]
        normal = np.cross(b - a, c - a)
        norm = np.linalg.norm(normal)
        if norm < 1e-9:
            continue
        normal /= norm
        offset = -float(normal @ a)
        count = int((np.abs(points @ normal + offset) < distance).sum())
        if count > best_count:
            best, best_count = (normal, offset), count
    return best


@dataclass
class GeometricCheck:
    transform: np.ndarray  # cam_i_from_cam_j
    fitness: float
    rmse_m: float
    inliers: int
    off_plane_inliers: int
    rotation_conditioning: float
    translation_conditioning: float
    agreement: int | None  # appearance matches explained by the transform
    reason: str | None
    weakest_translation: np.ndarray | None = None  # [3] unit direction the geometry constrains least


def _conditioning(block: np.ndarray) -> float:
    values = np.linalg.eigvalsh(block)
    return float(values[0] / values[-1]) if values[-1] > 0 else 0.0


def assess(source: Cloud, target: Cloud, transform: np.ndarray, config: GeometricConfig, rng: np.random.Generator
           ) -> GeometricCheck:
    """The acceptance measures of ``transform`` (target_from_source) at the finest level."""
    src = source.points @ transform[:3, :3].T + transform[:3, 3]
    tgt, tgt_n, tree = target.levels[-1]
    cutoff = 2.0 * config.voxels_m[-1]
    dist, idx = tree.query(src, distance_upper_bound=cutoff)
    close = np.isfinite(dist)
    inliers = int(close.sum())
    fitness = inliers / len(src)
    rmse = float(np.sqrt(np.mean(dist[close] ** 2))) if inliers else np.inf
    normal, offset = _dominant_plane(tgt, config.plane_distance_m, rng)
    off_plane = int((np.abs(src[close] @ normal + offset) > config.plane_distance_m).sum())
    if inliers >= 6:
        p, n = src[close], tgt_n[idx[close]]
        jac = np.concatenate([np.cross(p - p.mean(axis=0), n), n], axis=1)
        info = jac.T @ jac
        rot_c, trans_c = _conditioning(info[:3, :3]), _conditioning(info[3:, 3:])
        weakest = np.linalg.eigh(info[3:, 3:])[1][:, 0]
    else:
        rot_c = trans_c = 0.0
        weakest = None
    reason = None
    if fitness < config.min_fitness:
        reason = f"geometric fitness {fitness:.2f}"
    elif rmse > config.max_rmse_m:
        reason = f"geometric rmse {rmse:.3f} m"
    elif off_plane < config.min_off_plane_inliers or off_plane < config.min_off_plane_share * inliers:
        reason = f"geometric support only on the dominant plane ({off_plane} of {inliers} inliers off it)"
    elif rot_c < config.min_rotation_conditioning or trans_c < config.min_translation_conditioning:
        reason = f"geometry leaves a direction free (conditioning rotation {rot_c:.3f}, translation {trans_c:.3f})"
    return GeometricCheck(transform, fitness, rmse, inliers, off_plane, rot_c, trans_c, None, reason, weakest)


def basin_spread(source: Cloud, target: Cloud, check: GeometricCheck, config: GeometricConfig) -> float:
    """How far (m) ICP restarted from the result shifted both ways along its weakest translation direction
    ends from the result: near 0 when the geometry pins the pose down, large when the clouds can slide."""
    if check.weakest_translation is None:
        return np.inf
    fine = dataclasses.replace(config, voxels_m=config.voxels_m[1:] or config.voxels_m)
    fine_source = Cloud(source.points, source.normals, source.levels[-len(fine.voxels_m):])
    fine_target = Cloud(target.points, target.normals, target.levels[-len(fine.voxels_m):])
    spread = 0.0
    for sign in (1.0, -1.0):
        start = check.transform.copy()
        start[:3, 3] += sign * config.basin_shift_m * check.weakest_translation
        end = _icp(fine_source, fine_target, start, fine)
        spread = max(spread, float(np.linalg.norm(end[:3, 3] - check.transform[:3, 3])))
    return spread


def _explained(transform: np.ndarray, pts_i: np.ndarray, pts_j: np.ndarray, registration: RegistrationConfig) -> int:
    """Appearance matches (points of i [M x 3] against points of j) the transform i_from_j explains."""
    if len(pts_i) == 0:
        return 0
    moved = pts_j @ transform[:3, :3].T + transform[:3, 3]
    limit = registration.inlier_base_m + registration.inlier_depth_slope * np.abs(pts_i[:, 2])
    return int((np.linalg.norm(moved - pts_i, axis=1) < limit).sum())


def register_geometric(cloud_i: Cloud, cloud_j: Cloud, previous: PairRegistration, pts_i: np.ndarray,
                       pts_j: np.ndarray, registration: RegistrationConfig, config: GeometricConfig,
                       rng: np.random.Generator) -> tuple[PairRegistration, GeometricCheck]:
    """Align frame j's cloud to frame i's (the pair's cam_i_from_cam_j), judge it, and return the pair's
    new record (accepted or not: the reason says why) with the measures it was judged by.

    pts_i, pts_j: [M x 3] the pair's appearance matches lifted in each camera (may be empty)."""
    starts = [np.eye(4)]
    if previous.num_inliers >= 3 and np.isfinite(previous.cam_i_from_cam_j).all():
        starts.append(previous.cam_i_from_cam_j)
    checks = [assess(cloud_j, cloud_i, _icp(cloud_j, cloud_i, s, config), config, rng) for s in starts]
    best = max(checks, key=lambda c: (c.reason is None, c.off_plane_inliers, -c.rmse_m))
    if best.reason is None:
        spread = basin_spread(cloud_j, cloud_i, best, config)
        if spread > config.basin_tolerance_m:
            best.reason = (f"geometry leaves a direction free (ICP restarted {config.basin_shift_m:.2f} m off ends "
                           f"{spread:.3f} m away)")
    if best.reason is None and len(pts_i) >= config.agreement_min_matches:
        best.agreement = _explained(best.transform, pts_i, pts_j, registration)
        needed = config.min_agreement * _explained(previous.cam_i_from_cam_j, pts_i, pts_j, registration) \
            if previous.num_inliers >= 3 else 0
        if best.agreement < needed:
            best.reason = f"geometry disagrees with the appearance matches ({best.agreement} vs {needed:.0f} needed)"
    accepted = best.reason is None
    reg = PairRegistration(
        previous.i, previous.j, best.transform if accepted else previous.cam_i_from_cam_j, previous.num_matches,
        best.off_plane_inliers if accepted else previous.num_inliers,
        best.fitness if accepted else previous.inlier_ratio, best.rmse_m if accepted else previous.residual_m,
        config.confidence * min(1.0, best.off_plane_inliers / (4.0 * config.min_off_plane_inliers)) if accepted else 0.0,
        accepted, None if accepted else f"{previous.reason}; {best.reason}",
        method="geometric" if accepted else previous.method)
    return reg, best


def geometric_candidates(regs: list[PairRegistration], config: GeometricConfig) -> list[int]:
    """Indices of rejected pairs to try again, nearest in time first, at most ``max_per_frame`` per frame."""
    used: dict[int, int] = {}
    chosen = []
    order = sorted(range(len(regs)), key=lambda k: (regs[k].j - regs[k].i, regs[k].i))
    for k in order:
        reg = regs[k]
        if reg.accepted or reg.j - reg.i > config.max_gap:
            continue
        if used.get(reg.i, 0) >= config.max_per_frame or used.get(reg.j, 0) >= config.max_per_frame:
            continue
        used[reg.i] = used.get(reg.i, 0) + 1
        used[reg.j] = used.get(reg.j, 0) + 1
        chosen.append(k)
    return chosen


def second_chance(regs: list[PairRegistration], frames: list[dict[str, Any]], store: FeatureStore,
                  registration: RegistrationConfig, config: GeometricConfig, seed: int = 0) -> dict[str, int]:
    """Try the chosen rejected pairs from geometry, replacing those it accepts in ``regs``; returns counts.

    The pairs are registered one after the other in frame order (they share one seeded generator); the clouds
    a block of them needs are made beforehand on the unit's CPU budget of threads (numpy's eigen-solver and
    SciPy's tree queries release the GIL), and dropped once no later pair needs them."""
    todo = sorted(geometric_candidates(regs, config) if config.enabled else [], key=lambda k: (regs[k].i, regs[k].j))
    clouds: dict[int, Cloud | None] = {}

    def make(f: int) -> Cloud | None:
        return make_cloud(load_depth(frames[f]), Camera.from_row(frames[f]), config)

    rng = np.random.default_rng(seed)
    accepted = 0
    block = 8  # pairs whose clouds are made together
    last_use = {f: n for n, k in enumerate(todo) for f in (regs[k].i, regs[k].j)}  # the last pair needing it
    workers = cpu_budget()
    with ThreadPoolExecutor(max_workers=workers) as pool:
        for start in track(range(0, len(todo), block), "geometric second chance"):
            chunk = todo[start : start + block]
            needed = sorted({f for k in chunk for f in (regs[k].i, regs[k].j)} - clouds.keys())
            clouds.update(zip(needed, pool.map(make, needed)))
            for k in chunk:
                regs[k] = _second_chance_pair(regs[k], clouds, store, registration, config, rng)
                accepted += regs[k].accepted
            for f in [f for f in clouds if last_use[f] < start + block]:
                del clouds[f]
    if todo:
        log.info("geometric second chance: %d of %d rejected close pairs accepted", accepted, len(todo))
    return {"geometric_tried": len(todo), "geometric_accepted": accepted}


def _second_chance_pair(reg: PairRegistration, clouds: dict[int, Cloud | None], store: FeatureStore,
                        registration: RegistrationConfig, config: GeometricConfig, rng: np.random.Generator
                        ) -> PairRegistration:
    """Pair ``reg`` registered from its frames' clouds and the appearance matches: its new record (``reg``
    itself when a frame has no cloud)."""
    ci, cj = clouds[reg.i], clouds[reg.j]
    if ci is None or cj is None:
        return reg
    pts_i = pts_j = np.zeros((0, 3))
    if store.counts[reg.i] and store.counts[reg.j]:
        desc = [torch.from_numpy(np.array(store.frame_descriptors(f), dtype=np.float32)) for f in (reg.i, reg.j)]
        m = syncmatch.match_ragged([desc[0]], [desc[1]], None, None, registration.matching(0.0))
        n = int(m.counts[0])
        pts_i = np.asarray(store.frame_points(reg.i), dtype=np.float64)[m.idx_a[0, :n].numpy()]
        pts_j = np.asarray(store.frame_points(reg.j), dtype=np.float64)[m.idx_b[0, :n].numpy()]
    return register_geometric(ci, cj, reg, pts_i, pts_j, registration, config, rng)[0]
