"""Dense depth alignment joined with the sparse bundle adjustment, with per-sequence self-calibration.

One windowed robust problem per window of frames (the windows of :mod:`stages.refine.bundle`), over

- one 6-dof pose per frame (cam_from_world, left increments as in bundle.py) and one world point per track,
- the calibration of the sequence: the rigid ``colour_from_depth`` offset D (6 dof), a depth scale s
  (metres of the world per metre the sensor reports) and a colour/depth time offset tau (s),

with four kinds of residuals:

1. reprojection of the track points (pixels, as bundle.py): ``(pi(K, C_f X) - uv) / pixel_sigma``;
2. the depth prior of each keypoint with depth, now in the *depth* camera:
   ``(z of (M_f D)^-1 C_f X - s z_meas) / sigma_z(z_meas)``;
3. dense point-to-plane residuals between the depth maps of the frames of the accepted graph edges (both
   directions of each edge, nothing else: the work grows with the edges, which grow linearly in frames):
   a subsample of frame j's valid depth pixels is lifted in j's depth camera, scaled by s, moved through
   ``M_j D`` (colour camera j), the world and ``(M_i D)^-1 C_i`` into i's depth camera, associated
   projectively with the pixel it lands on in i's depth map, and scored against the tangent plane there:
   ``n . (y - s q) / sigma_z(z)``;
4. Gaussian priors keeping D at the identity, s at 1 and tau at 0 unless the data move them
   (``calibration_sigma_*``).

``M_f = exp((dt_f + tau) xi_f)`` moves colour camera f to where it was when the depth image was taken:
``dt_f`` is the known difference of the frame's depth and colour timestamps, tau the unknown constant
offset, and xi_f the local body velocity (twist per second) from the neighbouring poses, computed once per
window from the poses the window starts from (a first-order model: the velocity's own dependence on the
poses is left out of the Jacobian).

Weights: every residual is divided by its noise (pixels, or the z^2-growing depth noise). The dense terms
are many and correlated (neighbouring pixels share the same surface error), so each edge direction's
residuals are further scaled so that together they weigh at most ``dense_points_per_edge`` independent
points: ``w_e = dense_weight * min(1, dense_points_per_edge / n_e)`` on the squared residuals. A pair
thus counts about as much as its keypoint matches whatever the resolution, neither swamping the sparse
terms nor vanishing. Robust loss (the bundle's ``loss`` / ``dense_loss_scale``) per residual; associations
farther than ``max_association_m`` or with normals more than ``max_normal_angle_deg`` apart are dropped.

Gauge: the frames in ``fixed`` (default frame 0) are held. A uniform scale of the depth maps and the
trajectory together is *not observable* from RGB-D data with a pinhole colour camera: a scaled world,
scaled depth maps and scaled translations reproject exactly. s is therefore only moved by the metric
lever arm of a colour-depth offset held near its prior, i.e. in practice it stays at 1 (see
docs/refinement.md); it is kept in the model so that a known or externally calibrated scale enters the
same equations.

Solver: Levenberg-Marquardt, re-linearised and re-associated every iteration, increments folded into the
state after each accepted step (so every Jacobian is taken at a zero increment); points eliminated with the
Schur complement; the reduced system over the window's free poses plus the 8 calibration parameters is
dense (6F + 8). Calibration Jacobians are forward differences of the vectorised residuals (8 extra
evaluations per iteration); pose and point Jacobians are analytic. The calibration is carried from window
to window: each window starts from the previous window's estimate, with the previous windows' information
about it as a prior.

Shapes: N frames, F frames of a window, O observations, T tracks, R dense residuals, E edges.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
from scipy.spatial.transform import Rotation

from stages.common.progress import track as progress_bar

from .bundle import (
    MIN_POINT_DEPTH_M,
    _fixed_mask,
    _initial_points,
    _invert,
    _rho,
    _skew,
    _track_filter,
)
from .config import BundleConfig, JointConfig  # BundleConfig: re-exported, as before
from .rolling_shutter import RollingShutter, body_velocity, row_phase, shutter_points  # body_velocity: re-exported
from .schur import PointSchur, sum_blocks
from .tracks import Tracks

logger = logging.getLogger("syncpose.refine")

NUM_CALIBRATION = 8  # rotation vector (3), translation (3) of colour_from_depth, log depth scale, time offset
CALIBRATION_NAMES = ("rx", "ry", "rz", "tx", "ty", "tz", "log_scale", "time_offset")


@dataclass
class Calibration:
    """colour_from_depth [4 x 4] (a depth-camera point d lands at R d + t in the colour camera), depth scale
    (world metres per sensor metre) and time offset (s; the depth image is taken at its timestamp + this)."""

    colour_from_depth: np.ndarray = field(default_factory=lambda: np.eye(4))
    depth_scale: float = 1.0
    time_offset_s: float = 0.0

    def vector(self) -> np.ndarray:
        """[8] (rotation vector, translation, log scale, time offset)."""
        return np.concatenate([Rotation.from_matrix(self.colour_from_depth[:3, :3]).as_rotvec(),
                               self.colour_from_depth[:3, 3], [np.log(self.depth_scale), self.time_offset_s]])

    def moved(self, delta: np.ndarray) -> Calibration:
        """The calibration after a left increment delta [8]."""
        dR = Rotation.from_rotvec(delta[:3]).as_matrix()
        out = np.eye(4)
        out[:3, :3] = dR @ self.colour_from_depth[:3, :3]
        out[:3, 3] = dR @ self.colour_from_depth[:3, 3] + delta[3:6]
        return Calibration(out, float(self.depth_scale * np.exp(delta[6])), float(self.time_offset_s + delta[7]))

    def offset_m(self) -> float:
        return float(np.linalg.norm(self.colour_from_depth[:3, 3]))

    def offset_deg(self) -> float:
        return float(np.degrees(np.linalg.norm(Rotation.from_matrix(self.colour_from_depth[:3, :3]).as_rotvec())))


@dataclass
class DenseFrame:
    """One frame's depth for the dense terms, undistorted to the pinhole model and decimated.

    z: [h x w] float32 metres (0 = invalid); smooth: [h x w] float32 box-smoothed depth (0 where the box is not
    all valid), from which normals are taken where needed (:func:`_normals`); k: [4] intrinsics at this
    resolution; samples: [S x 3] lifted sample points (scale 1, depth camera); sample_normals: [S x 3]."""

    z: np.ndarray
    smooth: np.ndarray
    k: np.ndarray
    samples: np.ndarray
    sample_normals: np.ndarray


def _lift(k: np.ndarray, rows: np.ndarray, cols: np.ndarray, z: np.ndarray) -> np.ndarray:
    """[K x 3] camera points of pixels (rows, cols [K]) with depths z [K], intrinsics k [K x 4] or [4]."""
    k = np.broadcast_to(k, (len(z), 4))
    return np.stack([(cols - k[:, 2]) / k[:, 0] * z, (rows - k[:, 3]) / k[:, 1] * z, z], 1)


def _normals(get: Callable[[np.ndarray, np.ndarray], np.ndarray], raw: np.ndarray, k: np.ndarray, rows: np.ndarray,
             cols: np.ndarray, h: int, w: int, r: int) -> np.ndarray:
    """Unit normals [K x 3] towards the camera (0 = none: near the border, missing depth or a depth edge).

    get(rows, cols) -> smoothed depth [K] at those pixels; raw: [K] raw depth at the pixels themselves;
    k: [K x 4] intrinsics; rows, cols: [K] int pixels of an h x w map. Central differences over +-r pixels."""
    ok = (rows >= r) & (rows < h - r) & (cols >= r) & (cols < w - r) & (raw > 0)
    rr, cc = np.clip(rows, r, h - 1 - r), np.clip(cols, r, w - 1 - r)
    zc, zr, zl, zd, zu = get(rr, cc), get(rr, cc + r), get(rr, cc - r), get(rr + r, cc), get(rr - r, cc)
    near = np.stack([zr, zl, zd, zu], 1)
    ok &= (zc > 0) & np.all(near > 0, axis=1)
    ok &= np.all(np.abs(near - zc[:, None]) < 0.05 * r * zc[:, None] + 0.01, axis=1)  # no depth edge
    rr, cc = rr.astype(np.float64), cc.astype(np.float64)
    dx = _lift(k, rr, cc + r, zr) - _lift(k, rr, cc - r, zl)
    dy = _lift(k, rr + r, cc, zd) - _lift(k, rr - r, cc, zu)
    n = np.cross(dx, dy)
    norm = np.linalg.norm(n, axis=1)
    ok &= norm > 1e-12
    n = n / np.where(ok, norm, 1.0)[:, None]
    n *= np.where(np.einsum("ki,ki->k", n, _lift(k, rr, cc, zc)) > 0, -1.0, 1.0)[:, None]
    return np.where(ok[:, None], n, 0.0)


def dense_frame(depth: np.ndarray, intrinsics: np.ndarray, config: JointConfig,
                undistort: Callable[[np.ndarray], np.ndarray] | None = None) -> DenseFrame:
    """A :class:`DenseFrame` from a depth map [H x W] (metres, 0 = invalid) on the colour camera's pixel grid.

    undistort: maps the map to the ideal pinhole grid (e.g. :func:`undistort_depth`); None = already ideal.
    intrinsics: [4] fx, fy, cx, cy of the full-resolution pinhole camera ((0, 0) = centre of the top-left pixel).
    Normals come from a (2r+1)^2 box-smoothed copy over +-r pixels: per-pixel differences of noisy depth
    (sensor noise grows as z^2) give normals too noisy to carry a point-to-plane residual.
    """
    import cv2

    depth = np.asarray(depth, dtype=np.float32)
    if undistort is not None:
        depth = undistort(depth)
    step = config.depth_decimation
    z = np.ascontiguousarray(depth[::step, ::step], dtype=np.float32)
    z[(z < config.min_depth_m) | (z > config.max_depth_m) | ~np.isfinite(z)] = 0.0
    fx, fy, cx, cy = np.asarray(intrinsics, dtype=np.float64)
    k = np.array([fx / step, fy / step, cx / step, cy / step])
    r = config.normal_radius
    valid = (z > 0).astype(np.float32)
    box = (2 * r + 1, 2 * r + 1)
    weight = cv2.blur(valid, box)
    smooth = np.where(weight > 0.999, cv2.blur(z * valid, box) / np.maximum(weight, 1e-6), 0.0).astype(np.float32)
    h, w = z.shape
    rows, cols = np.nonzero(z > 0)
    stride = max(1, int(len(rows) // (2 * config.dense_samples)))  # twice the samples: some have no normal
    rows, cols = rows[::stride], cols[::stride]
    normals = _normals(lambda a, b: smooth[a, b].astype(np.float64), z[rows, cols], k[None], rows, cols, h, w, r)
    good = np.flatnonzero(np.any(normals != 0, axis=1))
    good = good[:: max(1, int(np.ceil(len(good) / config.dense_samples)))]
    points = _lift(k, rows[good].astype(np.float64), cols[good].astype(np.float64), z[rows[good], cols[good]].astype(np.float64))
    return DenseFrame(z, smooth, k, points, normals[good])


def undistort_depth(camera) -> Callable[[np.ndarray], np.ndarray]:  # noqa: ANN001 - stages.common.rgbd.Camera
    """A function mapping a depth map taken through ``camera``'s lens distortion to its ideal pinhole grid
    (nearest neighbour: depths are never blended across edges); identity when there is no distortion."""
    from stages.common.rgbd import undistortion_maps

    maps = undistortion_maps(camera)
    if maps is None:
        return lambda depth: depth
    import cv2

    map_x, map_y = maps
    return lambda depth: cv2.remap(np.asarray(depth, dtype=np.float32), map_x, map_y, cv2.INTER_NEAREST).astype(
        np.float64)


@dataclass
class JointResult:
    """world_from_cam: [N x 4 x 4]; calibration: the sequence's estimate; costs summed over windows."""

    world_from_cam: np.ndarray
    calibration: Calibration
    initial_cost: float
    final_cost: float
    num_observations: int
    num_dense: int  # dense residuals associated in the last iteration, summed over windows
    num_edges: int
    seconds: float
    num_windows: int = 0
    iterations: int = 0


def _exp_rigid(xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """[K x 6] (rotation vector, translation) -> rotations [K x 3 x 3], translations [K x 3] (t taken as is)."""
    return Rotation.from_rotvec(xi[:, :3]).as_matrix(), xi[:, 3:].copy()


def depth_trajectory(world_from_cam: np.ndarray, timestamps: np.ndarray, depth_timestamps: np.ndarray | None,
                     calibration: Calibration) -> np.ndarray:
    """[N x 4 x 4] world_from_depthcam: where each frame's depth camera was when its depth image was taken,
    world_from_cam(t_f) exp((dt_f + tau) xi_f) colour_from_depth, the model of :func:`joint_adjust`.

    world_from_cam: [N x 4 x 4] colour poses; timestamps, depth_timestamps: [N] s (None = the same)."""
    world_from_cam = np.asarray(world_from_cam, dtype=np.float64)
    timestamps = np.asarray(timestamps, dtype=np.float64)
    dt = np.zeros(len(timestamps)) if depth_timestamps is None else np.asarray(depth_timestamps) - timestamps
    delta = (dt + calibration.time_offset_s)[:, None] * body_velocity(world_from_cam, timestamps)
    M = np.tile(np.eye(4), (len(timestamps), 1, 1))
    M[:, :3, :3], M[:, :3, 3] = _exp_rigid(delta)
    return world_from_cam @ M @ calibration.colour_from_depth


class _Window:
    """The joint problem of one window; see the module docstring. All frame indices are local (0..F-1)."""

    def __init__(self, cam_from_world, free, obs, points, edges, dense, velocity, depth_dt, calibration,
                 calib_prior, config: JointConfig, timestamps: np.ndarray | None = None,
                 shutter: RollingShutter | None = None):
        self.C = cam_from_world.copy()  # [F x 4 x 4] current poses (increments folded in)
        self.free = free
        self.F = len(free)
        self.free_index = np.cumsum(free) - 1
        self.nf = int(free.sum())
        self.obs_frame, self.obs_point, self.uv, self.z, self.k = obs
        self.X = points.copy()
        self.edges = edges  # [E x 2] (target i, source j), local
        self.dense = dense  # list of DenseFrame per local frame (None = no depth)
        self.velocity, self.depth_dt, self.timestamps = velocity, depth_dt, timestamps
        self.calib = calibration
        self.prior_mean, self.prior_info = calib_prior  # [8], [8 x 8]
        self.config = config
        self.z_store = self.z.copy()
        self._set_depth(self.z_store)
        self.cos_normal = np.cos(np.radians(config.max_normal_angle_deg))
        self.active = config.prior_sigmas() > 1e-8  # calibration parameters estimated (the others held)
        self.shutter = shutter  # a rolling shutter with its readout held: pixels seen at their rows' times
        if shutter is not None:
            self.obs_velocity = shutter.velocity[self.obs_frame]
            self.obs_phase = row_phase(self.uv[:, 1], shutter.row_span[self.obs_frame])
        self._prepare_dense()

    # --- the calibration's per-frame transforms ---------------------------------------------------
    def cam_from_depth(self, calib: Calibration) -> tuple[np.ndarray, np.ndarray]:
        """Per local frame: rotation [F x 3 x 3] and translation [F x 3] of M_f D (colour cam from depth cam)."""
        delta = (self.depth_dt + calib.time_offset_s)[:, None] * self.velocity
        Rm, tm = _exp_rigid(delta)
        R = Rm @ calib.colour_from_depth[:3, :3]
        t = np.einsum("fij,j->fi", Rm, calib.colour_from_depth[:3, 3]) + tm
        return R, t

    def _set_depth(self, z: np.ndarray) -> None:
        b = self.config.bundle
        self.z = z
        self.has_depth = z > 0
        self.sigma_z = b.depth_sigma_base_m + b.depth_sigma_quadratic * z**2

    def resample_keypoint_depth(self, C, calib) -> None:
        """Read each observation's depth where its point lands in its frame's *depth* image (the keypoint's
        own pixel only when D is the identity and tau 0); 0 where that pixel has no depth or lies on a depth
        edge. Frames without a dense depth map keep the depth stored with the keypoint."""
        Rd, td = self.cam_from_depth(calib)
        f = self.obs_frame
        p = np.einsum("oij,oj->oi", C[f, :3, :3], self.X[self.obs_point]) + C[f, :3, 3]
        y = np.einsum("oji,oj->oi", Rd[f], p - td[f])  # depth camera
        z = self.z_store.copy()
        for fr in np.unique(f):
            frame = self.dense[fr]
            if frame is None:
                continue
            sel = np.flatnonzero(f == fr)
            yz = np.where(y[sel, 2] > 1e-3, y[sel, 2], 1.0)
            u = np.rint(frame.k[0] * y[sel, 0] / yz + frame.k[2]).astype(np.int64)
            v = np.rint(frame.k[1] * y[sel, 1] / yz + frame.k[3]).astype(np.int64)
            h, w = frame.z.shape
            inside = (y[sel, 2] > 1e-3) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
            value = np.zeros(len(sel))
            ok = np.flatnonzero(inside)
            raw = frame.z[v[ok], u[ok]].astype(np.float64)
            normal = _normals(lambda a, b: frame.smooth[a, b].astype(np.float64), raw, frame.k[None], v[ok], u[ok], h, w,
                              self.config.normal_radius)
            smooth = np.any(normal != 0, axis=1)  # not on a depth edge
            value[ok[smooth]] = raw[smooth]
            z[sel] = value
        self._set_depth(z)

    # --- sparse terms -------------------------------------------------------------------------------
    def sparse(self, C, X, calib, with_jacobian: bool):
        """Normalised residuals [O x 3] (u, v, z in the depth camera), and when asked the Jacobians:
        d/d pose increment [O x 3 x 6] (0 for held frames), d/d point [O x 3 x 3]."""
        b = self.config.bundle
        f = self.obs_frame
        R, t = C[f, :3, :3], C[f, :3, 3]
        p = np.einsum("oij,oj->oi", R, X[self.obs_point]) + t
        q, d_shutter = p, None  # where the pixel saw the point (at its row's time with a rolling shutter)
        if self.shutter is not None:
            q, d_shutter = shutter_points(p, self.obs_velocity, self.obs_phase, self.shutter.readout_s)
        qz = np.maximum(q[:, 2], 1e-3)
        fx, fy, cx, cy = self.k.T
        Rd, td = self.cam_from_depth(calib)
        g = Rd[f][:, :, 2]  # third row of (M D)^-1's rotation = third column of M D's
        zd = np.einsum("oi,oi->o", g, p - td[f])
        res = np.stack([(fx * q[:, 0] / qz + cx - self.uv[:, 0]) / b.pixel_sigma,
                        (fy * q[:, 1] / qz + cy - self.uv[:, 1]) / b.pixel_sigma,
                        np.where(self.has_depth, (zd - calib.depth_scale * self.z) / self.sigma_z, 0.0)], 1)
        if not with_jacobian:
            return res
        A = np.zeros((len(f), 3, 3))  # d res / d camera point
        A[:, 0, 0] = fx / qz / b.pixel_sigma
        A[:, 0, 2] = -fx * q[:, 0] / qz**2 / b.pixel_sigma
        A[:, 1, 1] = fy / qz / b.pixel_sigma
        A[:, 1, 2] = -fy * q[:, 1] / qz**2 / b.pixel_sigma
        if d_shutter is not None:
            A[:, :2] = A[:, :2] @ d_shutter
        A[:, 2, :] = np.where(self.has_depth, 1.0 / self.sigma_z, 0.0)[:, None] * g
        J_pose = np.concatenate([A @ -_skew(p), A], 2)
        J_pose[~self.free[f]] = 0.0
        return res, J_pose, A @ R

    # --- dense terms ----------------------------------------------------------------------------------
    def _prepare_dense(self) -> None:
        """Stack the window's depth maps and concatenate every edge direction's source samples once."""
        shapes = {f.z.shape for f in self.dense if f is not None}
        self.dense_ok = len(shapes) == 1 and len(self.edges) > 0
        if not self.dense_ok:
            if len(shapes) > 1:
                logger.warning("joint refinement: depth maps of different sizes in one window; no dense terms")
            return
        (h, w), F = shapes.pop(), self.F
        self.z_stack = np.zeros((F, h, w), dtype=np.float32)
        self.s_stack = np.zeros((F, h, w), dtype=np.float32)
        self.k_stack = np.ones((F, 4))
        for f, frame in enumerate(self.dense):
            if frame is not None:
                self.z_stack[f], self.s_stack[f], self.k_stack[f] = frame.z, frame.smooth, frame.k
        usable = [e for e, (i, j) in enumerate(self.edges)
                  if self.dense[i] is not None and self.dense[j] is not None and len(self.dense[j].samples)]
        self.src_edge = np.concatenate([np.full(len(self.dense[self.edges[e, 1]].samples), e) for e in usable]) \
            if usable else np.zeros(0, dtype=np.int64)
        self.src_d1 = np.concatenate([self.dense[self.edges[e, 1]].samples for e in usable]) if usable else np.zeros((0, 3))
        self.src_n = np.concatenate([self.dense[self.edges[e, 1]].sample_normals for e in usable]) if usable \
            else np.zeros((0, 3))
        self.dense_ok = len(self.src_edge) > 0

    def _chain(self, C, calib) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per edge direction: A (colour j from depth j), B (colour i from colour j), G (depth i from colour i),
        each [E x 4 x 4]."""
        Rd, td = self.cam_from_depth(calib)
        ei, ej = self.edges[:, 0], self.edges[:, 1]
        A = np.tile(np.eye(4), (len(self.edges), 1, 1))
        A[:, :3, :3], A[:, :3, 3] = Rd[ej], td[ej]
        G = np.tile(np.eye(4), (len(self.edges), 1, 1))
        G[:, :3, :3], G[:, :3, 3] = Rd[ei], td[ei]
        return A, C[ei] @ _invert(C[ej]), _invert(G)

    def associate(self, C, calib):
        """Projective association of every edge direction's samples at the current state. Returns a dict of
        per-residual arrays (edge direction id, target i, source j, source point d1 [R x 3], target point
        q1 [R x 3] (scale 1), target normal n [R x 3], sigma [R], edge weight [R]) or None."""
        if not getattr(self, "dense_ok", False):
            return None
        s = calib.depth_scale
        A, B, G = self._chain(C, calib)
        T = G @ B @ A  # depth camera i from depth camera j
        e = self.src_edge
        y = np.einsum("rab,rb->ra", T[e, :3, :3], s * self.src_d1) + T[e, :3, 3]
        i = self.edges[e, 0]
        k = self.k_stack[i]
        front = y[:, 2] > 1e-3
        zt = np.where(front, y[:, 2], 1.0)
        u = np.rint(k[:, 0] * y[:, 0] / zt + k[:, 2]).astype(np.int64)
        v = np.rint(k[:, 1] * y[:, 1] / zt + k[:, 3]).astype(np.int64)
        _, h, w = self.z_stack.shape
        idx = np.flatnonzero(front & (u >= 0) & (u < w) & (v >= 0) & (v < h))
        zq = self.z_stack[i[idx], v[idx], u[idx]].astype(np.float64)
        fi = i[idx]
        nq = _normals(lambda a, b: self.s_stack[fi, a, b].astype(np.float64), zq, self.k_stack[fi], v[idx], u[idx], h,
                      w, self.config.normal_radius)
        ok = (zq > 0) & np.any(nq != 0, axis=1)
        idx, zq, nq = idx[ok], zq[ok], nq[ok]
        kk = k[idx]
        q1 = np.stack([(u[idx] - kk[:, 2]) / kk[:, 0] * zq, (v[idx] - kk[:, 3]) / kk[:, 1] * zq, zq], 1)
        dist = np.linalg.norm(y[idx] - s * q1, axis=1)
        ns = np.einsum("rab,rb->ra", T[e[idx], :3, :3], self.src_n[idx])
        keep = (dist < self.config.max_association_m) & (np.einsum("ri,ri->r", ns, nq) > self.cos_normal)
        idx, q1, nq = idx[keep], q1[keep], nq[keep]
        counts = np.bincount(e[idx], minlength=len(self.edges))
        enough = counts[e[idx]] >= 10  # an edge direction with fewer associations is left out
        idx, q1, nq = idx[enough], q1[enough], nq[enough]
        if len(idx) == 0:
            return None
        b = self.config.bundle
        z = self.src_d1[idx, 2]
        n_e = counts[e[idx]].astype(np.float64)
        return {"edge": e[idx], "i": i[idx], "j": self.edges[e[idx], 1], "d1": self.src_d1[idx], "q1": q1, "n": nq,
                "sigma": b.depth_sigma_base_m + b.depth_sigma_quadratic * z**2,
                "weight": self.config.dense_weight * np.minimum(1.0, self.config.dense_points_per_edge / n_e)}

    def dense_residuals(self, C, calib, assoc, with_jacobian: bool):
        """Normalised point-to-plane residuals [R] and, when asked, d/d pose i [R x 6], d/d pose j [R x 6].
        The chain of transforms is composed once per edge direction, then applied to its residuals."""
        A, B, G = self._chain(C, calib)
        e, s = assoc["edge"], calib.depth_scale
        d = s * assoc["d1"]
        if not with_jacobian:
            T = G @ B @ A
            y = np.einsum("rab,rb->ra", T[e, :3, :3], d) + T[e, :3, 3]
            return np.einsum("ra,ra->r", assoc["n"], y - s * assoc["q1"]) / assoc["sigma"]
        P = np.einsum("rab,rb->ra", A[e, :3, :3], d) + A[e, :3, 3]  # colour camera j
        Y = np.einsum("rab,rb->ra", B[e, :3, :3], P) + B[e, :3, 3]  # colour camera i
        y = np.einsum("rab,rb->ra", G[e, :3, :3], Y) + G[e, :3, 3]  # depth camera i
        res = np.einsum("ra,ra->r", assoc["n"], y - s * assoc["q1"]) / assoc["sigma"]
        m = np.einsum("rba,rb->ra", G[e, :3, :3], assoc["n"]) / assoc["sigma"][:, None]  # d res / d Y
        a = np.einsum("rba,rb->ra", B[e, :3, :3], m)  # R_j R_i^T m (B's rotation is R_i R_j^T)
        J_i = np.concatenate([np.cross(Y, m), m], 1)
        J_j = np.concatenate([np.cross(a, P), -a], 1)
        J_i[~self.free[assoc["i"]]] = 0.0
        J_j[~self.free[assoc["j"]]] = 0.0
        return res, J_i, J_j

    # --- cost -----------------------------------------------------------------------------------------
    def robust(self, sparse_res, dense_res, assoc, calib):
        """Robust cost and IRLS weights: (cost, sparse row weights [O x 3], dense weights [R])."""
        b = self.config.bundle
        s2 = np.stack([sparse_res[:, 0] ** 2 + sparse_res[:, 1] ** 2, sparse_res[:, 2] ** 2], 1)
        rho, w = _rho(s2, b.loss, b.loss_scale)
        cost = 0.5 * (rho[:, 0].sum() + rho[self.has_depth, 1].sum())
        w_sparse = np.stack([w[:, 0], w[:, 0], w[:, 1]], 1)
        w_dense = np.zeros(0)
        if assoc is not None:
            rho_d, wd = _rho(dense_res**2, b.loss, self.config.dense_loss_scale)
            cost += 0.5 * float((assoc["weight"] * rho_d).sum())
            w_dense = assoc["weight"] * wd
        diff = calib.vector() - self.prior_mean
        cost += 0.5 * float(diff @ self.prior_info @ diff)
        return float(cost), w_sparse, w_dense

    def cost(self, C, X, calib, assoc) -> float:
        sres = self.sparse(C, X, calib, False)
        dres = self.dense_residuals(C, calib, assoc, False) if assoc is not None else np.zeros(0)
        return self.robust(sres, dres, assoc, calib)[0]

    def apply(self, dp: np.ndarray, dl: np.ndarray, dc: np.ndarray):
        """State after a step: pose increments [6 nf], point steps [T x 3], calibration step [8]."""
        C = self.C.copy()
        if self.nf:
            dR, dv = _exp_rigid(dp.reshape(-1, 6))
            C[self.free, :3, :3] = dR @ self.C[self.free, :3, :3]
            C[self.free, :3, 3] = np.einsum("fij,fj->fi", dR, self.C[self.free, :3, 3]) + dv
        return C, self.X + dl, self.calib.moved(dc)

    # --- Levenberg-Marquardt ------------------------------------------------------------------------
    def solve(self) -> tuple[float, float, int, int]:
        """Minimise; returns (initial cost, final cost, iterations, dense residuals of the last association)."""
        nf, T, F = self.nf, len(self.X), self.F
        pt = self.obs_point
        lam, nu = 1e-4, 2.0
        eps = 1e-6
        assoc = self.associate(self.C, self.calib)
        self.resample_keypoint_depth(self.C, self.calib)
        cost0 = self.cost(self.C, self.X, self.calib, assoc)
        iterations = 0
        ncam = 6 * F + NUM_CALIBRATION  # all frames of the window; held ones are dropped below
        calib_rows = np.broadcast_to(6 * F + np.arange(NUM_CALIBRATION), (len(pt), NUM_CALIBRATION))
        schur = PointSchur(np.concatenate([6 * self.obs_frame[:, None] + np.arange(6), calib_rows], 1), pt, T, ncam)
        keep = np.concatenate([np.repeat(self.free, 6), np.ones(NUM_CALIBRATION, dtype=bool)])
        for it in range(1, self.config.max_iterations + 1):
            iterations = it
            if self.timestamps is not None:  # the local velocity from the current poses (held in the Jacobian)
                self.velocity = body_velocity(_invert(self.C), self.timestamps)
            assoc = self.associate(self.C, self.calib)
            self.resample_keypoint_depth(self.C, self.calib)
            cost = self.cost(self.C, self.X, self.calib, assoc)
            sres, J_pose, J_point = self.sparse(self.C, self.X, self.calib, True)
            if assoc is not None:
                dres, J_i, J_j = self.dense_residuals(self.C, self.calib, assoc, True)
            else:
                dres = np.zeros(0)
            _, w_s, w_d = self.robust(sres, dres, assoc, self.calib)
            # Calibration Jacobians by forward differences (the poses and points held).
            J_cs = np.zeros(sres.shape + (NUM_CALIBRATION,))
            J_cd = np.zeros((len(dres), NUM_CALIBRATION))
            for c in np.flatnonzero(self.active):
                delta = np.zeros(NUM_CALIBRATION)
                delta[c] = eps
                moved = self.calib.moved(delta)
                J_cs[:, :, c] = (self.sparse(self.C, self.X, moved, False) - sres) / eps
                if assoc is not None:
                    J_cd[:, c] = (self.dense_residuals(self.C, moved, assoc, False) - dres) / eps
            H = np.zeros((ncam, ncam))
            g = np.zeros(ncam)
            # sparse: rows of [pose f (6) | calib (8)] per observation (observations are sorted by frame)
            f = self.obs_frame
            Jc_all = np.concatenate([J_pose, J_cs], 2)  # [O x 3 x 14]
            W = w_s[:, :, None]
            per_frame, grad_f = _grouped_normal_equations(Jc_all.reshape(-1, 14), w_s.ravel(), sres.ravel(),
                                                          np.repeat(f, 3), F)
            for fr in range(F):
                sl = slice(6 * fr, 6 * fr + 6)
                H[sl, sl] += per_frame[fr, :6, :6]
                H[sl, 6 * F:] += per_frame[fr, :6, 6:]
                H[6 * F:, sl] += per_frame[fr, 6:, :6]
                g[sl] += grad_f[fr, :6]
            H[6 * F:, 6 * F:] += per_frame[:, 6:, 6:].sum(0)
            g[6 * F:] += grad_f[:, 6:].sum(0)
            WJl_T = np.swapaxes(W * J_point, 1, 2)  # batched matrix products: several times faster than einsum
            Hll = sum_blocks(WJl_T @ J_point, pt, T)
            gl = sum_blocks((WJl_T @ sres[:, :, None])[:, :, 0], pt, T)
            Hcl_o = np.swapaxes(W * Jc_all, 1, 2) @ J_point  # [O x 14 x 3]
            # dense: rows of [pose i (6) | pose j (6) | calib (8)] per residual
            if assoc is not None:
                Jd = np.concatenate([J_i, J_j, J_cd], 1)  # [R x 20]
                e = assoc["edge"]
                blocks_d, grad_d = _grouped_normal_equations(Jd, w_d, dres, e, len(self.edges))
                for k_e in np.unique(e):
                    i_e, j_e = self.edges[k_e]
                    idx = np.concatenate([6 * i_e + np.arange(6), 6 * j_e + np.arange(6), 6 * F + np.arange(8)])
                    H[np.ix_(idx, idx)] += blocks_d[k_e]
                    g[idx] += grad_d[k_e]
            # calibration prior
            diff = self.calib.vector() - self.prior_mean
            H[6 * F:, 6 * F:] += self.prior_info
            g[6 * F:] += self.prior_info @ diff
            # keep the free poses and the calibration
            H, g = H[np.ix_(keep, keep)], g[keep]
            diag_c = np.maximum(np.diag(H), 1e-9)
            diag_l = np.maximum(np.einsum("tii->ti", Hll), 1e-9)
            while True:
                Hll_d = Hll.copy()
                Hll_d[:, [0, 1, 2], [0, 1, 2]] += lam * diag_l
                Hll_inv = np.linalg.inv(Hll_d)
                reduction, reduced_g = schur.reduce(Hcl_o, Hll_inv, gl)
                reduced = H - reduction[np.ix_(keep, keep)]
                S = reduced + np.diag(lam * diag_c)
                rhs = -g + reduced_g[keep]
                try:
                    dc_all = scipy.linalg.cho_solve(scipy.linalg.cho_factor(S), rhs)
                except (np.linalg.LinAlgError, ValueError):
                    dc_all = np.linalg.lstsq(S, rhs, rcond=None)[0]
                dc_full = np.zeros(ncam)
                dc_full[keep] = dc_all
                dl = -np.einsum("tij,tj->ti", Hll_inv, gl + schur.transpose_times(Hcl_o, dc_full))
                C_new, X_new, calib_new = self.apply(dc_all[:6 * nf], dl, dc_all[6 * nf:])
                new_cost = self.cost(C_new, X_new, calib_new, assoc)
                if new_cost < cost:
                    lam = max(lam / 3.0, 1e-9)
                    nu = 2.0
                    break
                lam *= nu
                nu *= 2.0
                if lam > 1e12:
                    return cost0, cost, it, 0 if assoc is None else len(assoc["i"])
            self.C, self.X, self.calib = C_new, X_new, calib_new
            self._reduced = reduced
            if cost - new_cost < self.config.function_tolerance * cost:
                break
        assoc = self.associate(self.C, self.calib)
        return cost0, self.cost(self.C, self.X, self.calib, assoc), iterations, 0 if assoc is None else len(assoc["i"])

    def calibration_information(self) -> np.ndarray:
        """[8 x 8] what the window's data and prior say about the calibration: the calibration block of the
        Gauss-Newton matrix of the last accepted step with the poses and points marginalised out (the
        next window's prior). The frames two windows share count in both (a mild over-confidence)."""
        reduced = getattr(self, "_reduced", None)
        if reduced is None:
            return self.prior_info
        p = 6 * self.nf
        Spp, Spc, Scc = reduced[:p, :p], reduced[:p, p:], reduced[p:, p:]
        if p:
            Scc = Scc - Spc.T @ np.linalg.lstsq(Spp + 1e-9 * np.eye(p), Spc, rcond=None)[0]
        info = 0.5 * (Scc + Scc.T)
        values, vectors = np.linalg.eigh(info)
        floor = np.linalg.eigvalsh(self.prior_info).min()
        return (vectors * np.maximum(values, floor)) @ vectors.T


def select_dense_edges(edges: np.ndarray, max_per_frame: int) -> np.ndarray:
    """[E x 2] frame pairs -> the [E' x 2] subset aligned densely: nearest in time first, each frame in at most
    ``max_per_frame`` of them (duplicates and self-pairs dropped)."""
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    edges = np.unique(np.sort(edges, axis=1), axis=0)
    edges = edges[edges[:, 0] != edges[:, 1]]
    order = np.lexsort((edges[:, 0], edges[:, 1] - edges[:, 0]))
    used: dict[int, int] = {}
    chosen = []
    for k in order:
        i, j = (int(v) for v in edges[k])
        if used.get(i, 0) < max_per_frame and used.get(j, 0) < max_per_frame:
            used[i] = used.get(i, 0) + 1
            used[j] = used.get(j, 0) + 1
            chosen.append(k)
    return edges[np.sort(np.array(chosen, dtype=np.int64))] if chosen else np.zeros((0, 2), dtype=np.int64)


def _grouped_normal_equations(J: np.ndarray, w: np.ndarray, r: np.ndarray, group: np.ndarray, count: int
                              ) -> tuple[np.ndarray, np.ndarray]:
    """Per group: sum w J^T J [count x p x p] and sum w J^T r [count x p], for rows J [M x p], weights w [M],
    residuals r [M] and group ids [M] sorted ascending (contiguous groups: one matrix product per group)."""
    p = J.shape[1]
    H = np.zeros((count, p, p))
    g = np.zeros((count, p))
    bounds = np.searchsorted(group, np.arange(count + 1))
    WJ = J * w[:, None]
    for k in np.flatnonzero(np.diff(bounds)):
        a, b = bounds[k], bounds[k + 1]
        H[k] = J[a:b].T @ WJ[a:b]
        g[k] = WJ[a:b].T @ r[a:b]
    return H, g


def joint_adjust(
    world_from_cam: np.ndarray,
    intrinsics: np.ndarray,
    tracks: Tracks,
    pixels: Callable[[np.ndarray, np.ndarray], np.ndarray],
    depths: Callable[[np.ndarray, np.ndarray], np.ndarray],
    dense_frames: Callable[[int], DenseFrame | None],
    edges: np.ndarray,
    timestamps: np.ndarray,
    depth_timestamps: np.ndarray | None = None,
    fixed: np.ndarray | None = None,
    config: JointConfig = JointConfig(),
    shutter: RollingShutter | None = None,
) -> JointResult:
    """Refine poses and estimate the calibration jointly from tracks and depth maps (module docstring).

    Args:
        world_from_cam: [N x 4 x 4] initial poses; intrinsics: [N x 4] (fx, fy, cx, cy) pinhole.
        tracks, pixels, depths: as for :func:`~stages.refine.bundle.bundle_adjust`.
        dense_frames: frame index -> its :class:`DenseFrame` (None: no usable depth); called once per
            frame per window, in frame order.
        edges: [E x 2] frame pairs (accepted graph edges) whose depth maps are aligned, both directions.
        timestamps: [N] colour timestamps (s); depth_timestamps: [N] (None = the same).
        fixed: frames held (mask or indices; None = frame 0), as for bundle_adjust.
        shutter: the colour camera's rolling shutter (its readout held), as for bundle_adjust.

    Returns:
        JointResult; frames no window constrains keep their initial pose.
    """
    start_time = time.perf_counter()
    world_from_cam = np.asarray(world_from_cam, dtype=np.float64)
    n = len(world_from_cam)
    if world_from_cam.shape != (n, 4, 4) or n == 0:
        raise ValueError(f"world_from_cam must be [N x 4 x 4] with N > 0, got {world_from_cam.shape}")
    intrinsics = np.asarray(intrinsics, dtype=np.float64)
    if intrinsics.shape != (n, 4):
        raise ValueError(f"intrinsics must be [{n} x 4], got {intrinsics.shape}")
    timestamps = np.asarray(timestamps, dtype=np.float64)
    depth_dt = np.zeros(n) if depth_timestamps is None else np.asarray(depth_timestamps, np.float64) - timestamps
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    if len(edges) and (edges.min() < 0 or edges.max() >= n):
        raise ValueError(f"edges reference frames outside 0..{n - 1}")
    edges = select_dense_edges(edges, config.max_edges_per_frame)
    fixed_mask = _fixed_mask(fixed, n)
    b = config.bundle

    uv_all = np.asarray(pixels(tracks.frame, tracks.keypoint), dtype=np.float64)
    z_all = np.asarray(depths(tracks.frame, tracks.keypoint), dtype=np.float64)
    z_all = np.where(np.isfinite(z_all) & (z_all > 0), z_all, 0.0)
    usable = np.all(np.isfinite(uv_all), axis=1)
    order = np.flatnonzero(usable)[np.argsort(tracks.frame[usable], kind="stable")]
    frame_s, track_s = tracks.frame[order].astype(np.int64), tracks.track[order].astype(np.int64)
    uv_s, z_s = uv_all[order], z_all[order]

    cam_from_world = _invert(world_from_cam)
    velocity = body_velocity(world_from_cam, timestamps)
    calibration = Calibration()
    sig = config.prior_sigmas()
    prior = (calibration.vector(), np.diag(1.0 / sig**2))
    done = np.zeros(n, dtype=bool)
    optimised = np.zeros(n, dtype=bool)
    stride = b.window - b.overlap
    starts = [0]
    while starts[-1] + b.window < n:
        starts.append(starts[-1] + stride)
    cache: dict[int, DenseFrame | None] = {}
    initial_cost = final_cost = 0.0
    num_windows = iterations = num_dense = num_obs = num_edges = 0
    for s in starts:
        e = min(s + b.window, n)
        for f in [f for f in cache if f < s]:
            del cache[f]  # frames before the window are done: memory stays bounded by the window
        for f in progress_bar([f for f in range(s, e) if f not in cache], "joint refinement: depth maps"):
            cache[f] = dense_frames(f)
        held = done[s:e] | fixed_mask[s:e]
        if not held.any():
            held[0] = True
        lo, hi = np.searchsorted(frame_s, [s, e])
        frame, track, uv, z = frame_s[lo:hi], track_s[lo:hi], uv_s[lo:hi], z_s[lo:hi]
        local = frame - s
        keep = _track_filter(track, np.ones(len(frame), dtype=bool), z, held[local], b.min_track_length)
        ids, point_of = np.unique(track[keep], return_inverse=True)
        points = _initial_points(point_of, len(ids), uv[keep], z[keep], intrinsics[frame[keep]],
                                 _invert(cam_from_world[frame[keep]]))
        cam = cam_from_world[frame[keep]]
        pz = np.einsum("oj,oj->o", cam[:, 2, :3], points[point_of]) + cam[:, 2, 3]
        front = pz >= MIN_POINT_DEPTH_M
        obs_local, obs_point = local[keep][front], point_of[front]
        window_edges = edges[(edges[:, 0] >= s) & (edges[:, 0] < e) & (edges[:, 1] >= s) & (edges[:, 1] < e)] - s
        window_edges = np.concatenate([window_edges, window_edges[:, ::-1]]) if len(window_edges) else window_edges
        free = np.zeros(e - s, dtype=bool)
        free[np.unique(obs_local)] = True
        if len(window_edges):
            free[np.unique(window_edges)] = True
        free &= ~held
        done[s:e] = True
        if not free.any():
            continue
        obs = (obs_local, obs_point, uv[keep][front], z[keep][front], intrinsics[frame[keep]][front])
        problem = _Window(cam_from_world[s:e], free, obs, points, window_edges, [cache[f] for f in range(s, e)],
                          velocity[s:e], depth_dt[s:e], calibration, prior, config, timestamps[s:e],
                          None if shutter is None else shutter.window(s, e))
        cost0, cost1, its, dense_count = problem.solve()
        cam_from_world[s:e] = problem.C
        optimised[s:e] |= free
        calibration = problem.calib
        prior = (calibration.vector(), problem.calibration_information())
        initial_cost += cost0
        final_cost += cost1
        num_windows += 1
        iterations += its
        num_dense += dense_count
        num_obs += len(obs_local)
        num_edges += len(window_edges)
        logger.debug("joint window [%d, %d): %d free frames, %d obs, %d dense, cost %.4g -> %.4g (%d iterations)",
                     s, e, int(free.sum()), len(obs_local), dense_count, cost0, cost1, its)

    refined = world_from_cam.copy()
    refined[optimised] = _invert(cam_from_world[optimised])
    result = JointResult(refined, calibration, initial_cost, final_cost, num_obs, num_dense, num_edges,
                         time.perf_counter() - start_time, num_windows, iterations)
    logger.info("joint_adjust: %d frames, %d windows, %d observations, %d dense residuals on %d edge directions, "
                "cost %.4g -> %.4g in %.2f s; calibration offset %.1f mm / %.2f deg, depth scale %.4f, time offset "
                "%.1f ms", n, num_windows, num_obs, num_dense, num_edges, initial_cost, final_cost, result.seconds,
                1000 * calibration.offset_m(), calibration.offset_deg(), calibration.depth_scale,
                1000 * calibration.time_offset_s)
    return result
