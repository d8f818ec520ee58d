"""Dense RGB-D odometry between nearby frames, as relative-pose factors for the bundle adjustment.

Keypoints lifted by depth use a few hundred pixels per frame; the depth and intensity of every pixel hold
more. Open3D's RGB-D odometry (``compute_rgbd_odometry`` with the hybrid term: photometric plus depth,
coarse to fine) aligns two frames on all their pixels. Here it runs between registered frames ``gaps``
apart, *started from the synchronized relative pose* (so it only has to refine it), and each result becomes
a :class:`~stages.refine.pose_factors.PoseFactors` edge that the bundle adjustment optimises together with
the reprojection and depth terms of the tracks: the tracks carry the wide baselines and loops, the
odometry the precision between neighbours.

Terms (``method``): ``hybrid`` is Open3D's legacy odometry above. ``point_to_plane`` is its tensor odometry
on the depth alone (point-to-plane, coarse to fine, Huber loss), about 3.6x faster per pair; started from the
ground truth perturbed by 2 mm / 0.2 deg on the accuracy benchmark's sequences it is 2-3x more precise than the
hybrid on easy, fast_motion and low_texture (0.6-0.7 mm against 1.4-1.8 mm between neighbours), about as
precise on the misregistered and real-like sensors, and lost (centimetres) where half the depth is missing
(depth_holes). ``lower_closure`` runs both and keeps the set whose triangle closure (below) is smaller (it
sees those failures, but picks the wrong term on misregistered depth). ``both`` (the default) uses the two
sets as separate factors, each weighted by its own closure: their errors partly average out, and with gap 4
added the misregistered and real-like sensors no longer lose accuracy (docs/refinement.md, "Both odometry
terms"). Each depth-only alignment runs on one Open3D thread (the pool runs several), so that its sums
come out the same from run to run.

Gating (a dense alignment can slide into a wrong minimum on texture-poor or repetitive views): a result is
used only when Open3D reports success, at least ``min_overlap`` of the source's valid depth pixels support
it, and it moves the synchronized relative pose by at most ``max_change_m`` / ``max_change_deg``.

Weight: Open3D's information matrix sums the point-to-point Jacobians of its N correspondences (unit noise,
independent points), which gives each edge's shape, information / N. Its scale comes from the sequence
itself (:func:`closure_noise`): with gaps 1 and 2, frames a, a+1, a+2 form a triangle of three edges whose
composition should be the identity, so the median translation left over (the closure) measures how
precise this sequence's odometry is, without ground truth. Each edge is scaled so that the median per-axis
translation noise of the edges is ``closure / closure_ratio`` (clamped to [``min_noise_m``,
``max_noise_m``]). On the accuracy benchmark's sequences the closure ranges from 0.3 mm (a long loop of
slow motion) to 5 mm (repetitive and low texture on a real-like sensor), and the odometry's true per-edge
error follows it (docs/refinement.md, "Odometry weights from triangle closure"): a fixed weight gave the
precise sequences too little and the noisy ones too much. With fewer than ``min_triangles`` closed
triangles an edge is counted as ``points_per_edge`` independent points of noise ``sigma_m`` instead:
information * points_per_edge / (N sigma_m^2). The closure cannot see a bias that every edge shares (depth
misregistered against colour, a depth scale): there the tracks' terms must carry the sequence.

Cost: images wider than ``max_width`` are aligned as block means (640 x 480 as 320 x 240: 4x less work; on the
TUM sample the bundle with either gave the same ATE, 1.81 vs 1.82 cm). Pairs are aligned in batches on the
unit's CPU budget (:func:`stages.common.cpus.cpu_budget`) of threads: Open3D releases the GIL. Each batch is
aligned with every term in turn, from frames read once for all of them. Its results are rounded through
float32 (:func:`_rounded`), because its OpenMP reductions change their last bits from run to run.
"""

from __future__ import annotations

import logging
import time
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from stages.common.cpus import cpu_budget
from stages.common.errors import InputError
from stages.common.rgbd import Camera, load_depth, load_grey, undistortion_maps
from stages.evaluate.metrics import rotation_angle

from .config import OdometryConfig
from .pose_factors import PoseFactors, triangle_closures

log = logging.getLogger("syncpose.refine")


class _RGBDImages:
    """Frames as Open3D RGB-D images (grey + metric depth), undistorted to the pinhole model where the camera has
    distortion, each frame decoded once for every term asked for (``legacy``: the hybrid term's images,
    ``tensor``: Open3D's tensor images, for the point-to-plane term); the last few are cached (each frame is used
    by the next ``max(gaps)`` frames)."""

    def __init__(self, frames: list[dict[str, Any]], config: OdometryConfig, keep: int,
                 kinds: tuple[str, ...] = ("legacy",)) -> None:
        self.frames, self.config, self.keep, self.kinds = frames, config, keep, kinds
        self.cache: OrderedDict[int, tuple[dict[str, Any], int] | None] = OrderedDict()

    def camera(self, f: int) -> Camera:
        return Camera.from_row(self.frames[f])

    def read(self, f: int) -> tuple[dict[str, Any], int] | None:
        """({kind: Open3D RGB-D image}, number of valid depth pixels) of frame f, or None when it cannot be read.
        Touches no shared state, so frames can be read on several threads (OpenCV's decoding releases the GIL)."""
        import cv2
        import open3d as o3d

        try:
            grey, depth = load_grey(self.frames[f]), load_depth(self.frames[f])
        except InputError as exc:
            log.warning("dense odometry: %s; frame %d gets no odometry", exc, f)
            return None
        maps = undistortion_maps(self.camera(f))
        if maps is not None:
            grey = cv2.remap(grey, *maps, interpolation=cv2.INTER_LINEAR)
            depth = cv2.remap(depth, *maps, interpolation=cv2.INTER_NEAREST)
        depth = np.where((depth > self.config.min_depth_m) & (depth < self.config.max_depth_m), depth, 0.0)
        step = decimation(self.camera(f).width, self.config.max_width)
        if step > 1:
            grey, depth = _block_mean(grey.astype(np.float32), step).astype(np.uint8), _block_depth(depth, step)
        images: dict[str, Any] = {}
        if "tensor" in self.kinds:  # the point-to-plane term reads only the depth; the image API wants 3 channels
            colour = np.repeat(np.ascontiguousarray(grey, dtype=np.float32)[..., None] / 255.0, 3, axis=2)
            images["tensor"] = o3d.t.geometry.RGBDImage(o3d.t.geometry.Image(o3d.core.Tensor(colour)),
                                                        o3d.t.geometry.Image(o3d.core.Tensor(
                                                            np.ascontiguousarray(depth, dtype=np.float32)[..., None])))
        if "legacy" in self.kinds:
            images["legacy"] = o3d.geometry.RGBDImage.create_from_color_and_depth(
                o3d.geometry.Image(np.ascontiguousarray(grey)),
                o3d.geometry.Image(np.ascontiguousarray(depth, dtype=np.float32)),
                depth_scale=1.0, depth_trunc=self.config.max_depth_m, convert_rgb_to_intensity=True)
        return images, int(np.count_nonzero(depth))

    def load(self, wanted: np.ndarray, pool: ThreadPoolExecutor) -> None:
        """Make frames ``wanted`` [K] available in ``cache`` (reading the missing ones on ``pool``), dropping the
        oldest beyond ``keep``."""
        missing = [int(f) for f in wanted if int(f) not in self.cache]
        for f, item in zip(missing, pool.map(self.read, missing)):
            self.cache[f] = item
        for f in wanted:
            self.cache.move_to_end(int(f))
        while len(self.cache) > self.keep:
            self.cache.popitem(last=False)


def decimation(width: int, max_width: int) -> int:
    """The integer factor that brings an image ``width`` pixels wide to at most ``max_width`` (0: never)."""
    return max(1, -(-width // max_width)) if max_width > 0 else 1


def decimated_intrinsics(camera: Camera, step: int) -> tuple[int, int, float, float, float, float]:
    """(width, height, fx, fy, cx, cy) of ``step`` x ``step`` block means: block (r, c) is centred on the full
    pixel (step r + (step - 1) / 2, step c + ...), pixel (0, 0) being the centre of the top-left pixel."""
    return (camera.width // step, camera.height // step, camera.fx / step, camera.fy / step,
            (camera.cx - (step - 1) / 2) / step, (camera.cy - (step - 1) / 2) / step)


def _block_parts(image: np.ndarray, step: int) -> list[list[np.ndarray]]:
    """[H x W] -> step x step strided views [H/step x W/step]: part [r][c] holds pixel (r, c) of every block (a
    partial last row/column is dropped)."""
    h, w = image.shape[0] // step, image.shape[1] // step
    return [[image[r : h * step : step, c : w * step : step] for c in range(step)] for r in range(step)]


def _block_mean(image: np.ndarray, step: int) -> np.ndarray:
    """[H x W] -> [H/step x W/step] means of step x step blocks (a partial last row/column is dropped): each block
    row summed left to right, then the rows top to bottom (the order numpy's mean over the block axes takes for
    2 x 2 blocks), on strided views, several times faster than reducing the interleaved axes."""
    rows = [sum(part[1:], part[0]) for part in _block_parts(image, step)]
    return sum(rows[1:], rows[0]) / image.dtype.type(step * step)


def _block_depth(depth: np.ndarray, step: int) -> np.ndarray:
    """Block means of a depth map where the whole block is valid and flat (spread within 5% of its depth),
    else 0: averaging across a depth edge would invent points between the surfaces."""
    parts = [p for row in _block_parts(depth, step) for p in row]
    lo, hi = parts[0].copy(), parts[0].copy()
    for part in parts[1:]:
        np.minimum(lo, part, out=lo)
        np.maximum(hi, part, out=hi)
    return np.where((lo > 0) & (hi - lo <= 0.05 * lo), _block_mean(depth, step), 0.0).astype(np.float32)


def _rounded(trans: np.ndarray, info: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """trans [4 x 4] and info [6 x 6] rounded through float32 (1e-9 m and rad at these sizes): Open3D sums
    its normal equations in OpenMP reductions whose order can change from run to run, which moves the last bits
    of its result; rounding keeps a resumed run equal to a clean one."""
    from scipy.spatial.transform import Rotation

    rotvec = Rotation.from_matrix(trans[:3, :3]).as_rotvec().astype(np.float32).astype(np.float64)
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    out[:3, 3] = trans[:3, 3].astype(np.float32)
    return out, info.astype(np.float32).astype(np.float64)


def odometry_pairs(registered: np.ndarray, gaps: tuple[int, ...]) -> np.ndarray:
    """[E x 2] (a, b) pairs of registered frames ``gap`` registered frames apart, for each gap, in frame order."""
    idx = np.flatnonzero(registered)
    pairs = [np.stack([idx[:-g], idx[g:]], 1) for g in gaps if 0 < g < len(idx)]
    if not pairs:
        return np.zeros((0, 2), dtype=np.int64)
    out = np.concatenate(pairs)
    return out[np.lexsort((out[:, 0], out[:, 1]))]


def dense_odometry(frames: list[dict[str, Any]], world_from_cam: np.ndarray, registered: np.ndarray,
                   config: OdometryConfig, pairs: np.ndarray | None = None) -> PoseFactors:
    """Relative-pose factors from dense RGB-D odometry (module docstring).

    frames: the rows of the frames manifest; world_from_cam: [N x 4 x 4] the starting poses (synchronized);
    registered: [N] bool (unregistered frames get no odometry); pairs: [E x 2] (a, b) to align instead of
    those ``config.gaps`` apart. Frames whose image or depth cannot be read get no factors (logged).
    ``config.method`` picks the term: ``hybrid`` (photometric + depth), ``point_to_plane`` (depth only),
    ``lower_closure`` (both; the one whose triangle closure is smaller, when both close enough triangles) or
    ``both`` (the two sets together, each weighted by its own closure)."""
    if config.method not in ("lower_closure", "both"):
        return _odometry_terms(frames, world_from_cam, registered, config, pairs, (config.method,))[config.method]
    results = _odometry_terms(frames, world_from_cam, registered, config, pairs, ("hybrid", "point_to_plane"))
    hybrid, plane = results["hybrid"], results["point_to_plane"]
    if config.method == "both":  # each set weighted by its own closure; a pair's two results err partly apart
        log.info("dense odometry: both terms kept (triangle closure hybrid %s, point-to-plane %s)",
                 _mm(*closure_noise(hybrid)), _mm(*closure_noise(plane)))
        return PoseFactors(np.concatenate([hybrid.a, plane.a]).astype(np.int64),
                           np.concatenate([hybrid.b, plane.b]).astype(np.int64),
                           np.concatenate([hybrid.cam_b_from_cam_a, plane.cam_b_from_cam_a]),
                           np.concatenate([hybrid.information, plane.information]),
                           group=np.concatenate([np.zeros(len(hybrid)), np.ones(len(plane))]),
                           far=hybrid.far + plane.far)
    (c_hybrid, n_hybrid), (c_plane, n_plane) = closure_noise(hybrid), closure_noise(plane)
    if c_plane is None or n_plane < config.min_triangles:
        chosen = hybrid
    elif c_hybrid is None or n_hybrid < config.min_triangles:
        chosen = plane
    else:
        chosen = plane if c_plane < c_hybrid else hybrid
    log.info("dense odometry: %s term kept (triangle closure hybrid %s, point-to-plane %s)",
             "point-to-plane" if chosen is plane else "hybrid", _mm(c_hybrid, n_hybrid), _mm(c_plane, n_plane))
    return chosen


def _mm(closure: float | None, triangles: int) -> str:
    return "none" if closure is None else f"{closure * 1000:.2f} mm on {triangles} triangles"


def _odometry_terms(frames: list[dict[str, Any]], world_from_cam: np.ndarray, registered: np.ndarray,
                    config: OdometryConfig, pairs: np.ndarray | None, terms: tuple[str, ...]) -> dict[str, PoseFactors]:
    """:func:`dense_odometry` with each of ``terms``: ``hybrid`` (Open3D's legacy photometric + depth odometry)
    and/or ``point_to_plane`` (its tensor odometry on the depth alone, with the point-to-point information matrix
    of the result, the same shape as the hybrid's). One pass over the pairs: each frame is read once for all terms.
    -> {term: factors}"""
    import open3d as o3d

    start = time.perf_counter()
    odometry = o3d.pipelines.odometry
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    option = odometry.OdometryOption(iteration_number_per_pyramid_level=o3d.utility.IntVector(
        list(config.iterations_per_level)), depth_diff_max=config.max_depth_diff_m, depth_min=config.min_depth_m,
        depth_max=config.max_depth_m)
    jacobian = odometry.RGBDOdometryJacobianFromHybridTerm()
    tensor = o3d.t.pipelines.odometry
    criteria = [tensor.OdometryConvergenceCriteria(n) for n in config.iterations_per_level]
    loss = tensor.OdometryLossParams(depth_outlier_trunc=config.max_depth_diff_m)
    workers = cpu_budget()
    batch = 16 * workers  # pairs aligned together
    if pairs is None:
        pairs = odometry_pairs(registered, config.gaps)
        keep = batch + 2 * max(config.gaps) + 2  # a batch touches about batch / len(gaps) + max(gaps) frames
    else:
        pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        pairs = pairs[registered[pairs[:, 0]] & registered[pairs[:, 1]]]
        keep = 2 * batch  # given pairs may touch two new frames each
    kind = {"hybrid": "legacy", "point_to_plane": "tensor"}
    images = _RGBDImages(frames, config, keep=keep, kinds=tuple(kind[t] for t in terms))
    intrinsic: dict[tuple[str, Camera], Any] = {}
    cam_from_world = np.linalg.inv(world_from_cam)

    def align(term: str, pair: np.ndarray) -> tuple[bool, np.ndarray, np.ndarray, np.ndarray, int] | None:
        """Open3D's odometry for one pair (it releases the GIL: the batch's threads run in parallel)."""
        a, b = int(pair[0]), int(pair[1])
        source, target = images.cache.get(a), images.cache.get(b)
        if source is None or target is None:
            return None
        init = cam_from_world[b] @ world_from_cam[a]  # cam_b_from_cam_a
        K = intrinsic[term, images.camera(a)]
        src, tgt = source[0][kind[term]], target[0][kind[term]]
        if term == "point_to_plane":
            try:
                result = tensor.rgbd_odometry_multi_scale(src, tgt, K, o3d.core.Tensor(init), 1.0, config.max_depth_m,
                                                          criteria, tensor.Method.PointToPlane, loss)
                info = tensor.compute_odometry_information_matrix(src.depth, tgt.depth, K, result.transformation,
                                                                  config.max_depth_diff_m, 1.0, config.max_depth_m)
            except RuntimeError:  # "Singular 6x6 linear system": too few depth points overlap (a refused pair)
                return False, init, init, np.zeros((6, 6)), source[1]
            return result.fitness > 0, init, result.transformation.numpy(), info.numpy(), source[1]
        ok, trans, info = odometry.compute_rgbd_odometry(src, tgt, K, init, jacobian, option)
        return ok, init, np.asarray(trans), np.asarray(info), source[1]

    kept: dict[str, tuple[list, list, list, list]] = {t: ([], [], [], []) for t in terms}
    refused = {t: {"failed": 0, "overlap": 0, "moved": 0} for t in terms}
    far: dict[str, list[tuple[int, int, np.ndarray]]] = {t: [] for t in terms}  # the "moved" ones
    seconds, reading = dict.fromkeys(terms, 0.0), 0.0  # aligning with each term, reading the frames
    threads = o3d.utility.get_max_threads()
    try:
        with ThreadPoolExecutor(max_workers=workers) as pool:
            for lo in range(0, len(pairs), batch):
                chunk = pairs[lo : lo + batch]
                began = time.perf_counter()
                images.load(np.unique(chunk), pool)
                reading += time.perf_counter() - began
                for f in np.unique(chunk):
                    camera = images.camera(int(f))
                    if (terms[0], camera) in intrinsic:
                        continue
                    w, h, fx, fy, cx, cy = decimated_intrinsics(camera, decimation(camera.width, config.max_width))
                    for term in terms:
                        intrinsic[term, camera] = (
                            o3d.core.Tensor(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]))
                            if term == "point_to_plane" else o3d.camera.PinholeCameraIntrinsic(w, h, fx, fy, cx, cy))
                for term in terms:
                    # the point-to-plane sums' order follows Open3D's own threads: with one each, runs are equal
                    o3d.utility.set_max_threads(1 if term == "point_to_plane" else threads)
                    began = time.perf_counter()
                    results = list(pool.map(lambda pair: align(term, pair), chunk))
                    seconds[term] += time.perf_counter() - began
                    for (a, b), result in zip(chunk, results):
                        _keep_result(a, b, result, config, kept[term], refused[term], far[term])
    finally:
        o3d.utility.set_max_threads(threads)
    out = {}
    for term in terms:
        a_out, b_out, meas, info_out = kept[term]
        if not a_out:
            log.info("dense odometry (%s): none of %d pairs kept (refused: %s)", term, len(pairs), refused[term])
            out[term] = PoseFactors.empty(far[term])
            continue
        factors = weighted(PoseFactors(np.array(a_out), np.array(b_out), np.array(meas), np.array(info_out),
                                       far=far[term]), config)
        log.info("dense odometry (%s): %d of %d pairs kept (refused: %s), noise %s, aligned in %.1f s", term,
                 len(factors), len(pairs), refused[term],
                 "fixed" if factors.noise_m is None else f"{factors.noise_m * 1000:.2f} mm", seconds[term])
        out[term] = factors
    log.info("dense odometry: %s in %.1f s (reading the frames %.1f s)", " and ".join(terms),
             time.perf_counter() - start, reading)
    return out


def _keep_result(a: int, b: int, result: tuple[bool, np.ndarray, np.ndarray, np.ndarray, int] | None,
                 config: OdometryConfig, kept: tuple[list, list, list, list], refused: dict[str, int],
                 far: list[tuple[int, int, np.ndarray]] | None = None) -> None:
    """Append one pair's alignment to ``kept`` (a, b, measurement, information / N) when it passes the gates
    (module docstring), else count why it did not in ``refused``; one refused for moving the starting pose too
    far also goes to ``far`` as (a, b, measurement)."""
    if result is None:
        return
    ok, init, trans, info, valid = result
    n = float(info[5, 5])  # the number of correspondences
    if not ok or n <= 0 or not np.isfinite(trans).all():
        refused["failed"] += 1
        return
    if n < config.min_overlap * valid:
        refused["overlap"] += 1
        return
    change = np.linalg.inv(init) @ trans
    if (np.linalg.norm(change[:3, 3]) > config.max_change_m
            or np.degrees(rotation_angle(change[None, :3, :3])[0]) > config.max_change_deg):
        refused["moved"] += 1
        if far is not None:
            far.append((a, b, np.asarray(trans, dtype=np.float64)))
        return
    trans, info = _rounded(trans, info)
    for column, value in zip(kept, (a, b, trans, info / n)):
        column.append(value)


def closure_noise(factors: PoseFactors) -> tuple[float | None, int]:
    """(median translation closure in metres, number of triangles) over the triangles of the factors: edges
    (x, y), (y, z) and (x, z) all present, the closure being the translation of M_xz^-1 M_yz M_xy (None when
    there is no triangle)."""
    closure = triangle_closures(factors)
    if not len(closure):
        return None, 0
    return float(np.median(np.linalg.norm(closure[:, :3, 3], axis=1))), len(closure)


def weighted(factors: PoseFactors, config: OdometryConfig) -> PoseFactors:
    """``factors`` whose information holds each edge's shape (Open3D's information / N) scaled to this sequence's
    noise (module docstring): the median per-axis translation noise of the edges becomes the triangle closure
    / ``closure_ratio``, or, with fewer than ``min_triangles`` triangles, the fixed ``points_per_edge`` points
    of noise ``sigma_m``."""
    closure, triangles = closure_noise(factors) if config.closure_ratio > 0 else (None, 0)
    if closure is None or triangles < config.min_triangles:
        return PoseFactors(factors.a, factors.b, factors.cam_b_from_cam_a,
                           factors.information * (config.points_per_edge / config.sigma_m**2), far=factors.far)
    noise = float(np.clip(closure / config.closure_ratio, config.min_noise_m, config.max_noise_m))
    diagonal = np.diagonal(factors.information[:, 3:, 3:], axis1=1, axis2=2)  # [E x 3] translation information
    unit = np.median(np.sqrt(1.0 / np.median(diagonal, axis=1)))  # the edges' median noise at unit scale
    return PoseFactors(factors.a, factors.b, factors.cam_b_from_cam_a, factors.information * (unit / noise) ** 2,
                       noise, far=factors.far)
