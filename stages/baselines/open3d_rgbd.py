"""Open3D RGB-D odometry with a loop-closing pose graph, in the style of Open3D's reconstruction system.

1. Odometry between consecutive frames (``compute_rgbd_odometry``, hybrid photometric + depth term),
   started from the identity, else from the previous motion, else from a feature guess (ORB matches
   lifted by depth, RANSAC on the 3D-3D correspondences) until one is supported by about as many depth
   pixels as recent pairs were (a wrong local minimum is supported by fewer); the best-supported result
   wins, and the chain gives every frame a first pose. A pair on which all fail is a tracking loss: the camera is
   assumed still and the loss is counted.
2. Loop closures between keyframes (every ``keyframe_interval``-th frame): pairs up to ``loop_window``
   keyframes apart, and pairs whose chained poses are close (revisits), registered by the same odometry
   from the chained guess (or the feature guess), kept when enough of the source's depth pixels agree.
3. ``global_optimization`` (Levenberg-Marquardt with line processes) over odometry edges (certain) and
   loop edges (uncertain, pruned when inconsistent), node 0 fixed.

Frames with distortion are undistorted first (colour bilinear, depth nearest), as Open3D's odometry
assumes a pinhole camera. Pose-graph conventions: a node holds world_from_cam; an edge (s, t) holds
cam_t_from_cam_s, the odometry's ``trans`` for source s and target t.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np
import pyarrow as pa

from .frames import SequenceFrames
from .types import BaselineConfig, BaselineError, BaselineResult

log = logging.getLogger("syncpose.baselines")


class _Images:
    """Loads frames as Open3D RGB-D images (undistorted where needed), keeping the last few (consecutive
    pairs load each frame once; loop closures reload theirs, so memory stays flat on long sequences)."""

    KEEP = 2

    def __init__(self, seq: SequenceFrames, depth_max_m: float) -> None:
        import open3d as o3d

        from stages.common.rgbd import Camera, undistortion_maps

        self.seq = seq
        self.depth_max = depth_max_m
        self.intrinsic = o3d.camera.PinholeCameraIntrinsic(seq.width, seq.height, seq.fx, seq.fy, seq.cx, seq.cy)
        self.maps = undistortion_maps(Camera(seq.width, seq.height, seq.fx, seq.fy, seq.cx, seq.cy, seq.distortion))
        self.cache: dict[int, Any] = {}

    def arrays(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(gray uint8 [H x W], depth float32 metres [H x W]) of frame position i, undistorted."""
        import cv2

        rgb = self.seq.read_rgb(i)
        depth = self.seq.read_depth_m(i)
        if self.maps is not None:
            rgb = cv2.remap(rgb, *self.maps, interpolation=cv2.INTER_LINEAR)
            depth = cv2.remap(depth, *self.maps, interpolation=cv2.INTER_NEAREST)
        return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), depth

    def rgbd(self, i: int) -> tuple[Any, int]:
        """(Open3D RGBDImage, number of valid depth pixels) of frame position i."""
        import open3d as o3d

        if i in self.cache:
            return self.cache[i]
        gray, depth = self.arrays(i)
        image = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(gray)), o3d.geometry.Image(np.ascontiguousarray(depth)),
            depth_scale=1.0, depth_trunc=self.depth_max, convert_rgb_to_intensity=True)
        valid = int(np.count_nonzero((depth > 0) & (depth < self.depth_max)))
        item = (image, valid)
        self.cache[i] = item
        while len(self.cache) > self.KEEP:
            self.cache.pop(next(iter(self.cache)))
        return item


def _kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The rigid T [4 x 4] minimising sum ||dst - T src||^2 for [M x 3] point sets."""
    ms, md = src.mean(0), dst.mean(0)
    U, _, Vt = np.linalg.svd((dst - md).T @ (src - ms))
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ S @ Vt
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, md - R @ ms
    return T


class _FeatureGuess:
    """ORB matches lifted by depth and a 3-point RANSAC: a rough cam_t_from_cam_s where odometry's prior fails."""

    def __init__(self, images: _Images, seed: int, inlier_m: float = 0.05, iterations: int = 300) -> None:
        import cv2

        self.images = images
        self.orb = cv2.ORB_create(nfeatures=1000)
        self.matcher = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)
        self.rng = np.random.default_rng(seed)
        self.inlier_m, self.iterations = inlier_m, iterations
        self.cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def _points(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        if i not in self.cache:
            gray, depth = self.images.arrays(i)
            kps, desc = self.orb.detectAndCompute(gray, None)
            seq = self.images.seq
            pts, keep = [], []
            for k, kp in enumerate(kps):
                u, v = int(round(kp.pt[0])), int(round(kp.pt[1]))
                z = float(depth[min(v, depth.shape[0] - 1), min(u, depth.shape[1] - 1)])
                if 0 < z < self.images.depth_max:
                    pts.append([(kp.pt[0] - seq.cx) * z / seq.fx, (kp.pt[1] - seq.cy) * z / seq.fy, z])
                    keep.append(k)
            described = desc[keep] if desc is not None and keep else np.zeros((0, 32), np.uint8)
            self.cache[i] = (np.array(pts).reshape(-1, 3), described)
        return self.cache[i]

    def guess(self, s: int, t: int) -> np.ndarray | None:
        ps, ds = self._points(s)
        pt, dt = self._points(t)
        if len(ds) < 6 or len(dt) < 6:
            return None
        matches = self.matcher.match(ds, dt)
        if len(matches) < 6:
            return None
        src = ps[[m.queryIdx for m in matches]]
        dst = pt[[m.trainIdx for m in matches]]
        best, best_count = None, 0
        for _ in range(self.iterations):
            pick = self.rng.choice(len(src), 3, replace=False)
            T = _kabsch(src[pick], dst[pick])
            count = int(np.sum(np.linalg.norm(src @ T[:3, :3].T + T[:3, 3] - dst, axis=1) < self.inlier_m))
            if count > best_count:
                best, best_count = pick, count
        if best is None or best_count < 6:
            return None
        T = _kabsch(src[best], dst[best])
        inliers = np.linalg.norm(src @ T[:3, :3].T + T[:3, 3] - dst, axis=1) < self.inlier_m
        return _kabsch(src[inliers], dst[inliers])


def estimate_open3d(frames: pa.Table, config: BaselineConfig) -> BaselineResult:
    """Open3D RGB-D odometry + loop-closing pose graph (see the module docstring)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    odometry = o3d.pipelines.odometry
    c = config.open3d
    start = time.perf_counter()
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    seq = SequenceFrames.from_table(frames)
    n = len(seq)
    images = _Images(seq, c.depth_max_m)
    features = _FeatureGuess(images, config.seed) if c.feature_init else None
    option = odometry.OdometryOption(depth_diff_max=c.max_depth_diff_m, depth_min=0.0, depth_max=c.depth_max_m)
    jacobian = odometry.RGBDOdometryJacobianFromHybridTerm()

    recent: list[float] = []  # fitness of the last accepted consecutive pairs

    def good_enough() -> float:
        """Fitness that ends the search over initial guesses: 90 % of what recent consecutive pairs reached
        (a wrong local minimum supports fewer of the source's depth pixels)."""
        return 0.9 * float(np.median(recent[-10:])) if recent else np.inf

    def register(s: int, t: int, inits: list[Any]) -> tuple[bool, np.ndarray, np.ndarray, float]:
        """Odometry from source s to target t from each initial guess in turn (a callable guess is computed
        only when reached) until one is good enough; the best-supported result wins."""
        source, valid = images.rgbd(s)
        target, _ = images.rgbd(t)
        best = (False, np.eye(4), np.eye(6), 0.0)
        for init in inits:
            if callable(init):
                init = init()
            if init is None:
                continue
            ok, trans, info = odometry.compute_rgbd_odometry(source, target, images.intrinsic, init, jacobian, option)
            fitness = float(info[5, 5]) / max(1, valid)  # info[5, 5] counts the correspondences
            if ok and fitness > best[3]:
                best = (True, np.asarray(trans), np.asarray(info), fitness)
            if best[3] >= good_enough():
                break
        return best

    keyframes = set(range(0, n, max(1, c.keyframe_interval))) | {n - 1}
    graph = reg.PoseGraph()
    world_from_cam = np.eye(4)
    graph.nodes.append(reg.PoseGraphNode(world_from_cam.copy()))
    chain = [world_from_cam.copy()]
    losses, previous = 0, np.eye(4)
    for t in range(1, n):
        s = t - 1
        guess = (lambda s=s, t=t: features.guess(s, t)) if features is not None else None
        ok, trans, info, fitness = register(s, t, [np.eye(4), previous, guess])
        if ok:
            recent.append(fitness)
        else:
            losses += 1
            trans, info = np.eye(4), np.eye(6) * 1e-3  # camera assumed still; a weak edge keeps the graph connected
            log.warning("open3d %s: odometry lost between frames %d and %d", seq.sequence, seq.indices[s],
                        seq.indices[t])
        previous = trans
        world_from_cam = world_from_cam @ np.linalg.inv(trans)  # world_from_t = world_from_s @ s_from_t
        chain.append(world_from_cam.copy())
        graph.nodes.append(reg.PoseGraphNode(world_from_cam.copy()))
        graph.edges.append(reg.PoseGraphEdge(s, t, trans, info, uncertain=False))

    # Loop closures between keyframes: near in time (window) or near in space (revisits).
    kf = sorted(keyframes)
    candidates: set[tuple[int, int]] = set()
    for a_pos, a in enumerate(kf):
        for b in kf[a_pos + 1: a_pos + 1 + c.loop_window]:
            candidates.add((a, b))
        near = []
        for b in kf[a_pos + 1 + c.loop_window:]:
            rel = np.linalg.inv(chain[b]) @ chain[a]
            angle = np.degrees(np.arccos(np.clip((np.trace(rel[:3, :3]) - 1) / 2, -1, 1)))
            dist = np.linalg.norm(rel[:3, 3])
            if dist < c.loop_radius_m and angle < c.loop_angle_deg:
                near.append((dist, b))
        for _, b in sorted(near)[: c.max_loops_per_keyframe]:
            candidates.add((a, b))
    tried = accepted = 0
    for a, b in sorted(candidates):
        if b - a <= 1:
            continue
        tried += 1
        init = np.linalg.inv(chain[b]) @ chain[a]  # cam_b_from_cam_a from the chain
        guess = (lambda a=a, b=b: features.guess(a, b)) if features is not None else None
        ok, trans, info, fitness = register(a, b, [init, guess])
        if ok and fitness >= c.min_loop_fitness:
            graph.edges.append(reg.PoseGraphEdge(a, b, trans, info, uncertain=True))
            accepted += 1

    option = reg.GlobalOptimizationOption(max_correspondence_distance=c.max_depth_diff_m,
                                          edge_prune_threshold=c.edge_prune_threshold,
                                          preference_loop_closure=c.preference_loop_closure, reference_node=0)
    edges_before = len(graph.edges)
    if accepted:
        reg.global_optimization(graph, reg.GlobalOptimizationLevenbergMarquardt(),
                                reg.GlobalOptimizationConvergenceCriteria(), option)
    poses = np.stack([np.asarray(node.pose) for node in graph.nodes])
    if not np.isfinite(poses).all():
        raise BaselineError("the pose graph optimisation returned non-finite poses")
    kept = accepted - (edges_before - len(graph.edges))
    info = {"registered": n - losses, "frames": n, "tracking_losses": losses, "keyframes": len(kf),
            "loops_tried": tried, "loops_accepted": accepted, "loops_kept": kept, "open3d": o3d.__version__}
    runtime = time.perf_counter() - start
    log.info("open3d %s: %d frames, %d tracking losses, %d/%d loop closures kept, %.1f s", seq.sequence, n, losses,
             kept, tried, runtime)
    return BaselineResult(poses, info, runtime)
