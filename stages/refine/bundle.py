"""Windowed RGB-D bundle adjustment: reprojection residuals plus a robust depth prior per observation.

Why: 3D-3D registration of depth-lifted keypoints inherits the sensor's depth errors (noise growing as
z^2, colour/depth misregistration), which shows up as a translation/scale bias of a few percent. Pixel
positions are far more precise than depth, so, as RGB-D SLAM back-ends do, we minimise per observation

    r_uv = (pi(K, cam_from_world X) - uv) / pixel_sigma                      (a 2-vector)
    r_z  = (z_pred - z_meas) / (depth_sigma_base_m + depth_sigma_quadratic * z_meas^2)   (where z_meas > 0)

over one 6-dof pose per frame and one 3D point per track, with the robust loss applied to each block
(0.5 * rho(|r_uv|^2) and 0.5 * rho(r_z^2), as Ceres does). The depth term is what fixes the scale
(reprojection alone is scale-free); its z^2 weighting lets near points carry the scale. A scale error
that the depth itself carries (a uniformly biased depth map) cannot be seen and is not removed.

A frame's keypoints may share an error (``frame_sigma_px``, estimated by :mod:`stages.refine.shared_error`):
each observation then weighs 1 / (1 + n f^2 / s^2) (:func:`frame_weights`), so that n of them together constrain
their frame no better than f allows.

Windows: frames [s, s + window) are optimised together, s = 0, window - overlap, ...; frames already
optimised by an earlier window (the overlap) and frames in ``fixed`` (default: frame 0) are held fixed
as the gauge; a window with no held frame holds its first one. A window's tracks are the tracks
restricted to its observations; their points are re-initialised each window by averaging the
depth-lifted observations in world coordinates under the current poses. Work per window is bounded
by the window size, so the whole run is linear in the number of frames.

Parametrisation: pose increments (omega, v) act on the left of the initial cam_from_world,
``p = exp(omega) (R0 X + t0) + v`` (the Jacobian in omega uses the SO(3) left Jacobian, so it is exact
at any omega); points are world coordinates.

Solver (chosen by measurement on a shared 2-core CPU, 30 frames x ~260 observations, poses perturbed
by up to 2 deg / 5 cm, Huber loss):
- ``"lm"`` (default): our Levenberg-Marquardt with the Schur complement on the points (chunked dense
  products, :mod:`stages.refine.schur`), vectorised in numpy, robust loss by iteratively reweighted least
  squares per residual block.
  Converges in 4 iterations to 0.08 deg / 0.36 cm max error (the noise floor: the same as from the
  true poses) in ~0.2 s. 200 frames x ~320 observations (7 windows of 40): ~1.5 s.
- ``"scipy"``: ``scipy.optimize.least_squares`` (trf, ``x_scale="jac"``, lsmr) with our analytic sparse
  Jacobian. With ``loss="linear"`` it reaches the same optimum in ~1 s, but with a robust loss it did
  not converge from these starting errors (max error still 1.7 deg / 8.7 cm after 100 evaluations:
  scipy rescales residuals and Jacobian per scalar residual, and almost every residual starts in the
  outlier regime). Kept as an independent cross-check.
- pyceres 2.6 (not used): pycolmap 4.2.1 does not export its compiled cost functions, so every
  residual block is a Python ``CostFunction`` callback. Measured: correct (same optimum in 4
  iterations) but 3.2 s for the same problem, ~80 us per block evaluation -- ~15x slower than "lm".

The dense pose solve uses LAPACK through OpenBLAS; when many processes share few cores, OpenBLAS's
threads can make it 100x slower (measured: 0.2 s instead of 1 ms for a 234 x 234 Cholesky): run such
jobs with OPENBLAS_NUM_THREADS=1.

Shapes: N frames, O observations, T tracks, F frames of a window.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.linalg
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix, csr_matrix
from scipy.spatial.transform import Rotation

from stages.common.poses import invert_rigid as _invert

from .config import LOSSES, SOLVERS, BundleConfig  # defined there so that reading them imports no scipy; re-exported
from .pose_factors import PoseFactors, adjoint, left_errors, whitening
from .rolling_shutter import RollingShutter, body_velocity, motion_during_readout, row_phase, shutter_points
from .schur import PointSchur, sum_blocks
from .tracks import Tracks

logger = logging.getLogger("syncpose.refine")

MIN_POINT_DEPTH_M = 0.05  # an observation whose initial point lies closer (or behind) is dropped
DEPTH_CLAMP_M = 1e-3  # projections clamp z here during iterations so a step cannot divide by zero


@dataclass(frozen=True)
class ReadoutProbe:
    """Stop estimating a rolling shutter early when it is not there: after ``iterations`` iterations of the
    first window that moves at least as fast as the whole sequence (median angular speed: it shows a shutter
    the sequence has), a readout that moves the rows by less than ``min_shift_px`` (at ``focal_px``, the
    sequence's median angular speed: :meth:`RollingShutter.shift_px`) raises :class:`ReadoutNotSeen`. Windows
    before it run in full; the probe looks once."""

    iterations: int
    min_shift_px: float
    focal_px: float


class ReadoutNotSeen(Exception):
    """The readout probe's verdict: after ``iterations`` iterations the readout ``readout_s`` moves the rows by
    ``shift_px`` only."""

    def __init__(self, readout_s: float, iterations: int, shift_px: float) -> None:
        super().__init__(f"readout {1000 * readout_s:.1f} ms after {iterations} iterations moves the rows by "
                         f"{shift_px:.2f} px")
        self.readout_s, self.iterations, self.shift_px = readout_s, iterations, shift_px


@dataclass
class BundleResult:
    """world_from_cam: [N x 4 x 4] float64 refined poses. Costs are the robust cost
    0.5 * sum rho(|r_block|^2) of the normalised residual blocks, summed over the windows (each
    window's cost at its start and at its end; a track spanning two windows counts in both).
    num_observations / num_tracks: distinct ones used by at least one window."""

    world_from_cam: np.ndarray
    initial_cost: float
    final_cost: float
    num_observations: int
    num_tracks: int
    seconds: float
    num_windows: int = 0
    iterations: int = 0  # summed over windows
    readout_s: float | None = None  # the rolling shutter's readout estimate (None: no rolling shutter modelled)
    # [len(tracks)] each observation's reprojection error (px) at the end of the last window that used it
    # (NaN: used by none), in the order of the tracks given
    pixel_error_px: np.ndarray | None = None


def _skew(v: np.ndarray) -> np.ndarray:
    """[K x 3] -> [K x 3 x 3] cross-product matrices."""
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def _so3_left_jacobian(omega: np.ndarray) -> np.ndarray:
    """[K x 3] rotation vectors -> [K x 3 x 3] left Jacobians of SO(3): d(exp(w) y)/dw = -[exp(w) y]x J."""
    theta = np.linalg.norm(omega, axis=-1)[:, None, None]
    W = _skew(omega)
    small = theta < 1e-5
    t = np.where(small, 1.0, theta)
    a = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(t)) / t**2)
    b = np.where(small, 1.0 / 6.0 - theta**2 / 120.0, (t - np.sin(t)) / t**3)
    return np.eye(3) + a * W + b * (W @ W)


def _rho(s: np.ndarray, loss: str, c: float) -> tuple[np.ndarray, np.ndarray]:
    """Robust loss of squared norms s (Ceres' scaled forms): (rho(s), rho'(s))."""
    c2 = c * c
    if loss == "linear":
        return s, np.ones_like(s)
    if loss == "huber":
        root = np.sqrt(np.maximum(s, c2))
        return np.where(s <= c2, s, 2.0 * c * root - c2), np.where(s <= c2, 1.0, c / root)
    if loss == "soft_l1":
        root = np.sqrt(1.0 + s / c2)
        return 2.0 * c2 * (root - 1.0), 1.0 / root
    return c2 * np.log1p(s / c2), 1.0 / (1.0 + s / c2)  # cauchy


def _block_norms(res: np.ndarray) -> np.ndarray:
    """[O x 3] normalised residuals -> [O x 2] squared norms of the (u, v) block and of the z residual."""
    return np.stack([res[:, 0] ** 2 + res[:, 1] ** 2, res[:, 2] ** 2], 1)


def _robust_cost(res: np.ndarray, has_depth: np.ndarray, loss: str, scale: float,
                 weight: np.ndarray | None = None) -> float:
    """0.5 * sum of rho over the reprojection blocks and the depth residuals that exist, each observation's
    two terms times its weight [O] (None: 1)."""
    rho, _ = _rho(_block_norms(res), loss, scale)
    if weight is not None:
        rho = rho * weight[:, None]
    return float(0.5 * (rho[:, 0].sum() + rho[has_depth, 1].sum()))


def frame_weights(obs_frame: np.ndarray, num_frames: int, pixel_sigma: float, frame_sigma_px: float) -> np.ndarray:
    """[O] weight of each observation when its frame's keypoints share an error of ``frame_sigma_px``.

    n independent observations of sigma s constrain their frame as one of sigma s / sqrt(n); an error common
    to all of them (motion blur, rolling shutter, a detector bias: the same shift for the whole frame) does
    not average out, so the frame is known to sqrt(s^2 / n + f^2) at best. Weighting each observation by
    1 / (1 + n f^2 / s^2) gives the frame that information, and leaves the relative-pose factors (dense
    odometry) their say where the keypoints are numerous but share the error. f = 0: all weights 1."""
    if frame_sigma_px <= 0:
        return np.ones(len(obs_frame))
    n = np.bincount(obs_frame, minlength=num_frames)[obs_frame].astype(np.float64)
    return 1.0 / (1.0 + n * (frame_sigma_px / pixel_sigma) ** 2)


class _WindowProblem:
    """The least-squares problem of one window.

    cam_from_world: [F x 4 x 4] poses of the window's frames (local indices 0..F-1).
    free: [F] bool frames whose pose is optimised.
    obs_frame: [O] local frame; obs_point: [O] local point 0..T-1; uv: [O x 2]; z: [O] (0 = none);
    obs_k: [O x 4] intrinsics of each observation's frame; points: [T x 3] initial world points.
    x = [6 per free frame (omega, v)] + [3 per point (world X)].
    """

    def __init__(self, cam_from_world, free, obs_frame, obs_point, uv, z, obs_k, points, config: BundleConfig,
                 factors: PoseFactors | None = None, shutter: RollingShutter | None = None):
        self.R0 = cam_from_world[:, :3, :3]
        self.t0 = cam_from_world[:, :3, 3]
        self.free = free
        self.free_index = np.cumsum(free) - 1
        self.num_free = int(free.sum())
        self.obs_frame, self.obs_point = obs_frame, obs_point
        self.obs_free = free[obs_frame]
        self.uv, self.z, self.k = uv, z, obs_k
        self.num_points = len(points)
        self.x0 = np.concatenate([np.zeros(6 * self.num_free), points.ravel()])
        self.has_depth = z > 0
        sigma_z = config.depth_sigma_base_m + config.depth_sigma_quadratic * z**2
        self.inv_sigma = np.stack(
            [np.full(len(z), 1.0 / config.pixel_sigma)] * 2 + [np.where(self.has_depth, 1.0 / sigma_z, 0.0)], 1
        )  # [O x 3]; the z row is 0 where there is no depth, so its residual and Jacobian vanish
        self.weight = frame_weights(obs_frame, len(free), config.pixel_sigma, config.frame_sigma_px)
        self._cache_x: np.ndarray | None = None
        self._structure: tuple | None = None
        # a rolling shutter (window-local frames): each observation seen at its row's time
        self.shutter = shutter
        self.readout = 0.0 if shutter is None else float(shutter.readout_s)
        if shutter is not None:
            self.obs_velocity = shutter.velocity[obs_frame]
            self.obs_phase = row_phase(uv[:, 1], shutter.row_span[obs_frame])
        # relative-pose factors (frames local to the window); their Jacobians are constant (first order)
        self.factors = factors if factors is not None and len(factors) else None
        if self.factors is not None:
            f = self.factors
            Lt = whitening(f.information)
            self.factor_Lt = Lt
            self.factor_Ja = -Lt @ adjoint(f.cam_b_from_cam_a) * free[f.a][:, None, None]
            self.factor_Jb = Lt * free[f.b][:, None, None]

    def _pose_increments(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per frame: rotation [F x 3 x 3], translation [F x 3], rotation vector [F x 3] (0 for fixed)."""
        F = len(self.free)
        omega = np.zeros((F, 3))
        v = np.zeros((F, 3))
        inc = x[: 6 * self.num_free].reshape(-1, 6)
        omega[self.free], v[self.free] = inc[:, :3], inc[:, 3:]
        return Rotation.from_rotvec(omega).as_matrix(), v, omega

    def evaluate(self, x: np.ndarray) -> np.ndarray:
        """[O x 3] normalised residuals (u, v, z) at x."""
        if self._cache_x is not None and np.array_equal(x, self._cache_x):
            return self._res
        dR, dv, omega = self._pose_increments(x)
        X = x[6 * self.num_free :].reshape(-1, 3)[self.obs_point]
        f = self.obs_frame
        y = np.einsum("oij,oj->oi", self.R0[f], X) + self.t0[f]
        p = np.einsum("oij,oj->oi", dR[f], y) + dv[f]
        d_shutter = None
        q = p  # the point where the pixel saw it (its row's time with a rolling shutter); the depth is at p
        if self.shutter is not None:
            q, d_shutter = shutter_points(p, self.obs_velocity, self.obs_phase, self.readout)
        qz = np.maximum(q[:, 2], DEPTH_CLAMP_M)
        fx, fy, cx, cy = self.k.T
        pred = np.stack([fx * q[:, 0] / qz + cx, fy * q[:, 1] / qz + cy, p[:, 2]], 1)
        meas = np.concatenate([self.uv, self.z[:, None]], 1)
        self._res = (pred - meas) * self.inv_sigma
        self._cache = (dR, dv, omega, p, q, qz, d_shutter)
        self._cache_x = x.copy()
        return self._res

    def set_readout(self, readout: float) -> None:
        self.readout = float(readout)
        self._cache_x = None

    def update_velocity(self, x: np.ndarray) -> None:
        """Re-estimate the frames' body velocities from the poses at x (needs the shutter's timestamps)."""
        self.obs_velocity = body_velocity(_invert(self.poses(x)), self.shutter.timestamps)[self.obs_frame]
        self._cache_x = None

    def _pixel_jacobian(self, q: np.ndarray, qz: np.ndarray) -> np.ndarray:
        """[O x 2 x 3] d(normalised pixel residual) / d(point q in the camera at the row's time)."""
        fx, fy = self.k[:, 0], self.k[:, 1]
        A = np.zeros((len(q), 2, 3))
        A[:, 0, 0] = fx / qz
        A[:, 0, 2] = -fx * q[:, 0] / qz**2
        A[:, 1, 1] = fy / qz
        A[:, 1, 2] = -fy * q[:, 1] / qz**2
        return A * self.inv_sigma[:, :2, None]

    def readout_jacobian(self, x: np.ndarray) -> np.ndarray:
        """[O x 3] d(normalised residual) / d(readout time) at x (the depth row does not depend on it)."""
        self.evaluate(x)
        _, _, _, p, q, qz, _ = self._cache
        out = np.zeros((len(p), 3))
        out[:, :2] = np.einsum("oij,oj->oi", self._pixel_jacobian(q, qz),
                               motion_during_readout(p, self.obs_velocity, self.obs_phase))
        return out

    def blocks(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(residuals [O x 3], d res / d pose increment [O x 3 x 6] (0 for fixed frames),
        d res / d point [O x 3 x 3]) at x."""
        res = self.evaluate(x)
        dR, dv, omega, p, q, qz, d_shutter = self._cache
        f = self.obs_frame
        A = np.zeros((len(f), 3, 3))  # d(normalised residual) / d(camera point p)
        A[:, :2] = self._pixel_jacobian(q, qz)
        if d_shutter is not None:
            A[:, :2] = A[:, :2] @ d_shutter
        A[:, 2, 2] = self.inv_sigma[:, 2]
        d_omega = -_skew(p - dv[f]) @ _so3_left_jacobian(omega)[f]  # p - v = exp(omega) y
        J_pose = np.concatenate([A @ d_omega, A], 2)
        J_pose[~self.obs_free] = 0.0
        J_point = A @ (dR[f] @ self.R0[f])
        return res, J_pose, J_point

    def factor_residuals(self, x: np.ndarray) -> np.ndarray:
        """[E x 6] whitened residuals of the relative-pose factors at x (empty without factors)."""
        if self.factors is None:
            return np.zeros((0, 6))
        C = self.poses(x)
        r = left_errors(C[self.factors.a], C[self.factors.b], self.factors.cam_b_from_cam_a)
        return np.einsum("eij,ej->ei", self.factor_Lt, r)

    def cost(self, x: np.ndarray, config: BundleConfig) -> float:
        cost = _robust_cost(self.evaluate(x), self.has_depth, config.loss, config.loss_scale, self.weight)
        if self.factors is not None:
            rho, _ = _rho(np.sum(self.factor_residuals(x) ** 2, 1), config.loss, config.factor_loss_scale)
            cost += 0.5 * float(rho.sum())
        return cost

    # --- flat views for scipy.optimize.least_squares -------------------------------------------
    def residuals(self, x: np.ndarray) -> np.ndarray:
        res = self.evaluate(x)
        return np.concatenate([res[:, :2].ravel(), res[self.has_depth, 2]])

    def jacobian(self, x: np.ndarray) -> csr_matrix:
        if self._structure is None:
            self._structure = self._sparse_structure()
        valid, perm, indices, indptr, shape = self._structure
        _, J_pose, J_point = self.blocks(x)
        data = np.concatenate([J_pose, J_point], 2).ravel()[valid][perm]
        return csr_matrix((data, indices, indptr), shape=shape)

    def _sparse_structure(self) -> tuple:
        O = len(self.obs_frame)
        depth_rank = np.cumsum(self.has_depth) - 1
        rows = np.stack([2 * np.arange(O), 2 * np.arange(O) + 1, 2 * O + depth_rank], 1)  # [O x 3]
        row_ok = np.stack([np.ones(O, bool), np.ones(O, bool), self.has_depth], 1)
        pose_col = 6 * np.where(self.obs_free, self.free_index[self.obs_frame], 0)
        point_col = 6 * self.num_free + 3 * self.obs_point
        cols = np.concatenate([pose_col[:, None] + np.arange(6), point_col[:, None] + np.arange(3)], 1)
        col_ok = np.concatenate([np.repeat(self.obs_free[:, None], 6, 1), np.ones((O, 3), bool)], 1)
        valid = (row_ok[:, :, None] & col_ok[:, None, :]).ravel()  # over [O x 3 x 9]
        r = np.broadcast_to(rows[:, :, None], (O, 3, 9)).ravel()[valid]
        c = np.broadcast_to(cols[:, None, :], (O, 3, 9)).ravel()[valid]
        shape = (2 * O + int(self.has_depth.sum()), len(self.x0))
        # The CSR structure once; `perm` maps CSR slots back to the order of the valid block entries.
        pattern = coo_matrix((np.arange(1, len(r) + 1, dtype=np.float64), (r, c)), shape=shape).tocsr()
        return valid, pattern.data.astype(np.int64) - 1, pattern.indices, pattern.indptr, shape

    def poses(self, x: np.ndarray) -> np.ndarray:
        """[F x 4 x 4] cam_from_world at x."""
        dR, dv, _ = self._pose_increments(x)
        out = np.tile(np.eye(4), (len(self.free), 1, 1))
        out[:, :3, :3] = dR @ self.R0
        out[:, :3, 3] = np.einsum("fij,fj->fi", dR, self.t0) + dv
        return out


def _levenberg_marquardt(problem: _WindowProblem, config: BundleConfig,
                         probe: tuple[int, Callable[[float], float], float] | None = None,
                         ) -> tuple[np.ndarray, int, str]:
    """Minimise the robust cost of ``problem`` from x0. Returns (x, iterations, reason it stopped). ``probe``:
    (iteration, readout -> row shift in px, least shift) raises :class:`ReadoutNotSeen` after that iteration when
    the shift of the current readout is below the least.

    Each iteration: IRLS weights rho'(|r_block|^2) per residual block, normal equations from the
    per-observation Jacobian blocks, damping lambda * diag(H) (Marquardt), points eliminated with the
    Schur complement (their 3 x 3 blocks are independent), a dense solve for the F free poses (and, with a
    rolling shutter to estimate, its readout time as one more unknown seen by every observation).
    """
    nf, T = problem.num_free, problem.num_points
    f_idx = problem.free_index[problem.obs_frame]
    pt = problem.obs_point
    readout = problem.shutter is not None and problem.shutter.estimate
    x = problem.x0.copy()
    cost = problem.cost(x, config)
    lam, nu = 1e-4, 2.0
    if cost <= 1e-300:  # exact fit (noise-free inputs): nothing to improve
        return x, 0, "zero cost"
    if readout:
        # every observation sees the readout (row 6F); a held frame's zero pose block points at a free frame's rows
        fo = np.ones(len(pt), dtype=bool)
        first_free = int(np.flatnonzero(problem.free)[0])
        pose_rows = 6 * np.where(problem.obs_free, f_idx, problem.free_index[first_free])
        rows = np.concatenate([pose_rows[:, None] + np.arange(6), np.full((len(pt), 1), 6 * nf)], 1)
        size = 6 * nf + 1
    else:
        fo = problem.obs_free
        rows, size = (6 * f_idx[fo])[:, None] + np.arange(6), 6 * nf
    schur = PointSchur(rows, pt[fo], T, size)
    reason = "max_iterations"
    for it in range(1, config.max_iterations + 1):
        res, J_pose, J_point = problem.blocks(x)
        if readout:
            J_pose = np.concatenate([J_pose, problem.readout_jacobian(x)[:, :, None]], 2)  # [O x 3 x 7]
        w = _row_weights(problem, config, res)
        WJp_T = np.swapaxes((w * J_pose)[fo], 1, 2)  # batched matrix products: several times faster than einsum
        Hpp_o = WJp_T @ J_pose[fo]  # [O' x k x k]
        Hpl_o = WJp_T @ J_point[fo]  # [O' x k x 3]
        g_o = (WJp_T @ res[fo][:, :, None])[:, :, 0]  # [O' x k]
        Hll, gl = _point_normal_equations(problem, res, J_point, w)
        of = problem.obs_free[fo]
        gp = sum_blocks(g_o[of, :6], f_idx[fo][of], nf).ravel()  # [6F]
        Hpp = scipy.linalg.block_diag(*sum_blocks(Hpp_o[of, :6, :6], f_idx[fo][of], nf)) if nf else np.zeros((0, 0))
        if problem.factors is not None:
            _add_factor_terms(problem, x, config, Hpp, gp)
        if readout:  # the border of the readout: its coupling with each free pose, and with itself
            border = sum_blocks(Hpp_o[of, :6, 6], f_idx[fo][of], nf).ravel()
            Hpp = np.block([[Hpp, border[:, None]], [border[None, :], np.array([[Hpp_o[:, 6, 6].sum()]])]])
            gp = np.concatenate([gp, [g_o[:, 6].sum()]])
        diag_p = np.maximum(np.diag(Hpp), 1e-9)
        diag_l = np.maximum(np.einsum("tii->ti", Hll), 1e-9)
        while True:
            Hll_d = Hll.copy()
            Hll_d[:, [0, 1, 2], [0, 1, 2]] += lam * diag_l
            Hll_inv = np.linalg.inv(Hll_d)  # [T x 3 x 3]
            reduction, reduced_g = schur.reduce(Hpl_o, Hll_inv, gl)
            S = Hpp + np.diag(lam * diag_p) - reduction
            rhs = -gp + reduced_g
            try:  # cho_factor: scipy 1.17's solve(assume_a="pos") is ~30x slower at this size
                dp = scipy.linalg.cho_solve(scipy.linalg.cho_factor(S), rhs) if size else np.zeros(0)
            except (np.linalg.LinAlgError, ValueError):
                dp = np.linalg.lstsq(S, rhs, rcond=None)[0]
            dl = -np.einsum("tij,tj->ti", Hll_inv, gl + schur.transpose_times(Hpl_o, dp))
            step = np.concatenate([dp[:6 * nf], dl.ravel()])
            x_new = x + step
            old_readout = problem.readout
            if readout:
                problem.set_readout(float(np.clip(old_readout + dp[6 * nf], 0.0, problem.shutter.max_readout_s)))
            new_cost = problem.cost(x_new, config)
            g = np.concatenate([gp, gl.ravel()])
            full_step = np.concatenate([dp, dl.ravel()])
            damping = np.concatenate([lam * diag_p, (lam * diag_l).ravel()])
            predicted = 0.5 * float(full_step @ (damping * full_step - g))
            if new_cost < cost:
                rho_gain = (cost - new_cost) / max(predicted, 1e-300)
                lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho_gain - 1.0) ** 3)
                nu = 2.0
                break
            if readout:
                problem.set_readout(old_readout)
            lam *= nu
            nu *= 2.0
            if lam > 1e12:
                return x, it, "no decrease (damping exhausted)"
        decrease = cost - new_cost
        x, cost = x_new, new_cost
        if problem.shutter is not None and problem.shutter.timestamps is not None:
            problem.update_velocity(x)
            cost = problem.cost(x, config)
        for _ in range(config.point_passes):
            x, lower = _point_pass(problem, config, x)
            if not lower:
                break
            cost = problem.cost(x, config)
        if probe is not None and it == probe[0]:
            shift = probe[1](problem.readout)
            if shift < probe[2]:
                raise ReadoutNotSeen(problem.readout, it, shift)
        if decrease < config.function_tolerance * cost:
            reason = "function_tolerance"
            break
        if np.linalg.norm(step) < 1e-10 * (np.linalg.norm(x) + 1e-10):
            reason = "step_tolerance"
            break
    return x, it, reason


def _row_weights(problem: _WindowProblem, config: BundleConfig, res: np.ndarray) -> np.ndarray:
    """[O x 3 x 1] IRLS weights of the residual rows (u, v, z) at residuals res [O x 3]: rho' of each block times
    the observation's weight."""
    _, w2 = _rho(_block_norms(res), config.loss, config.loss_scale)
    w2 = w2 * problem.weight[:, None]
    return np.stack([w2[:, 0], w2[:, 0], w2[:, 1]], 1)[:, :, None]


def _point_normal_equations(problem: _WindowProblem, res: np.ndarray, J_point: np.ndarray, w: np.ndarray
                            ) -> tuple[np.ndarray, np.ndarray]:
    """The track points' own normal equations: (Hll [T x 3 x 3], gl [T x 3]) from residuals res [O x 3], their
    point Jacobians J_point [O x 3 x 3] and row weights w [O x 3 x 1]."""
    T, pt = problem.num_points, problem.obs_point
    WJl = w * J_point
    Hll = sum_blocks(np.swapaxes(J_point, 1, 2) @ WJl, pt, T)
    gl = sum_blocks((np.swapaxes(WJl, 1, 2) @ res[:, :, None])[:, :, 0], pt, T)
    return Hll, gl


def _point_costs(problem: _WindowProblem, config: BundleConfig, res: np.ndarray) -> np.ndarray:
    """[T] each track point's share of the robust cost (its observations' terms) at residuals res [O x 3]."""
    rho, _ = _rho(_block_norms(res), config.loss, config.loss_scale)
    per_obs = (rho[:, 0] + np.where(problem.has_depth, rho[:, 1], 0.0)) * problem.weight
    return 0.5 * np.bincount(problem.obs_point, per_obs, minlength=problem.num_points)


def _point_pass(problem: _WindowProblem, config: BundleConfig, x: np.ndarray) -> tuple[np.ndarray, bool]:
    """One pass over the track points with the poses held: each point's IRLS Gauss-Newton step (3 x 3 normal
    equations, lightly damped), kept for the points whose own cost it lowers (the poses' factors do not depend
    on the points, so the total falls by the sum). -> (x, whether any point moved)."""
    res, _, J_point = problem.blocks(x)
    Hll, gl = _point_normal_equations(problem, res, J_point, _row_weights(problem, config, res))
    Hll[:, [0, 1, 2], [0, 1, 2]] += 1e-6 * np.maximum(np.einsum("tii->ti", Hll), 1e-9)
    dl = -np.linalg.solve(Hll, gl[:, :, None])[:, :, 0]
    before = _point_costs(problem, config, res)
    x_try = x.copy()
    x_try[6 * problem.num_free:] += dl.ravel()
    after = _point_costs(problem, config, problem.evaluate(x_try))
    better = after < before
    if not better.any():
        return x, False
    out = x.copy()
    out[6 * problem.num_free:] += (dl * better[:, None]).ravel()
    return out, True


def _add_factor_terms(problem: _WindowProblem, x: np.ndarray, config: BundleConfig, Hpp: np.ndarray,
                      gp: np.ndarray) -> None:
    """Add the relative-pose factors' IRLS normal equations to Hpp [6F' x 6F'] and gp [6F'] in place."""
    f = problem.factors
    r = problem.factor_residuals(x)
    _, w = _rho(np.sum(r**2, 1), config.loss, config.factor_loss_scale)
    idx, nf = problem.free_index, problem.num_free
    H_blocks, g_blocks = Hpp.view(), gp.view()
    H_blocks.shape, g_blocks.shape = (nf, 6, nf, 6), (nf, 6)  # views (raises rather than copy): written in place
    ends = ((f.a, problem.factor_Ja), (f.b, problem.factor_Jb))
    for frame, J in ends:
        ok = problem.free[frame]
        weighted_JT = w[ok, None, None] * np.swapaxes(J[ok], 1, 2)  # w J^T [E' x 6 x 6]
        np.add.at(g_blocks, idx[frame[ok]], (weighted_JT @ r[ok][:, :, None])[:, :, 0])
    for fr1, J1 in ends:
        for fr2, J2 in ends:
            ok = problem.free[fr1] & problem.free[fr2]
            blocks = w[ok, None, None] * np.einsum("eri,erj->eij", J1[ok], J2[ok])
            np.add.at(H_blocks, (idx[fr1[ok]], slice(None), idx[fr2[ok]], slice(None)), blocks)


def lift(uv: np.ndarray, z: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Back-project pixels: uv [O x 2], z-depth [O], intrinsics [O x 4] (fx, fy, cx, cy) -> [O x 3] camera points."""
    x = (uv[:, 0] - k[:, 2]) / k[:, 0] * z
    y = (uv[:, 1] - k[:, 3]) / k[:, 1] * z
    return np.stack([x, y, z], 1)


def _fixed_mask(fixed: np.ndarray | None, n: int) -> np.ndarray:
    mask = np.zeros(n, dtype=bool)
    if fixed is None:
        mask[0] = True
        return mask
    fixed = np.asarray(fixed)
    if fixed.dtype == bool:
        if fixed.shape != (n,):
            raise ValueError(f"fixed as a mask must be [{n}] bool, got {fixed.shape}")
        return fixed.copy()
    fixed = fixed.astype(np.int64).ravel()
    if fixed.size and (fixed.min() < 0 or fixed.max() >= n):
        raise ValueError(f"fixed frame indices must lie in 0..{n - 1}")
    mask[fixed] = True
    return mask


def bundle_adjust(
    world_from_cam: np.ndarray,
    intrinsics: np.ndarray,
    tracks: Tracks,
    pixels: Callable[[np.ndarray, np.ndarray], np.ndarray],
    depths: Callable[[np.ndarray, np.ndarray], np.ndarray],
    fixed: np.ndarray | None = None,
    config: BundleConfig = BundleConfig(),
    pose_factors: PoseFactors | None = None,
    shutter: RollingShutter | None = None,
    probe: ReadoutProbe | None = None,
) -> BundleResult:
    """Refine camera poses by windowed bundle adjustment with a depth prior (module docstring).

    Args:
        world_from_cam: [N x 4 x 4] float64 initial poses, OpenCV camera axes, column vectors.
        intrinsics: [N x 4] (fx, fy, cx, cy) per frame; pixel (0, 0) is the centre of the top-left
            pixel; pixels are undistorted.
        tracks: observations grouped into tracks (at most one per frame per track).
        pixels: pixels(frame [O], keypoint [O]) -> [O x 2] undistorted pixel coordinates.
        depths: depths(frame [O], keypoint [O]) -> [O] sensor z-depth in metres (0 or non-finite = none).
        fixed: frames held fixed: [N] bool mask or int indices. None = frame 0. A window where no frame
            is fixed (by this, or by an earlier window) holds its first frame.
        config: see :class:`BundleConfig`.
        pose_factors: relative-pose measurements between frames (e.g. dense RGB-D odometry), optimised with
            the tracks (:mod:`stages.refine.pose_factors`); a window uses those with both frames inside it.
        shutter: a rolling-shutter colour camera (:mod:`stages.refine.rolling_shutter`), N frames; its readout
            is estimated window by window (each starting from the previous estimate) when it asks for that.
        probe: stop early (raising :class:`ReadoutNotSeen`) where that readout is too small to matter.

    Returns:
        BundleResult; frames that no window could constrain keep their initial pose.

    Notes:
        Tracks without any depth observation inside a window are left out of it (their point has no
        depth-based initialisation). Observations whose initial point lies behind or within
        MIN_POINT_DEPTH_M of the camera are left out.
    """
    start_time = time.perf_counter()
    world_from_cam = np.asarray(world_from_cam, dtype=np.float64)
    intrinsics = np.asarray(intrinsics, dtype=np.float64)
    n = len(world_from_cam)
    if world_from_cam.shape != (n, 4, 4) or n == 0:
        raise ValueError(f"world_from_cam must be [N x 4 x 4] with N > 0, got {world_from_cam.shape}")
    if intrinsics.shape != (n, 4):
        raise ValueError(f"intrinsics must be [{n} x 4] (fx, fy, cx, cy), got {intrinsics.shape}")
    if len(tracks) and (tracks.frame.min() < 0 or tracks.frame.max() >= n):
        raise ValueError(f"track observations reference frames outside 0..{n - 1}")
    fixed_mask = _fixed_mask(fixed, n)
    if pose_factors is not None and len(pose_factors):
        if config.solver != "lm":
            raise ValueError(f"relative-pose factors need the 'lm' solver, got {config.solver!r}")
        ends = np.concatenate([pose_factors.a, pose_factors.b])
        if ends.min() < 0 or ends.max() >= n:
            raise ValueError(f"relative-pose factors reference frames outside 0..{n - 1}")
    if config.frame_sigma_px > 0 and config.solver != "lm":
        raise ValueError(f"frame_sigma_px needs the 'lm' solver, got {config.solver!r}")
    if shutter is not None and (config.solver != "lm" or len(shutter.velocity) != n):
        raise ValueError(f"a rolling shutter needs the 'lm' solver and one velocity per frame ({n}), got "
                         f"{config.solver!r} and {len(shutter.velocity)}")

    frame_all = tracks.frame.astype(np.int64)
    uv_all = np.asarray(pixels(tracks.frame, tracks.keypoint), dtype=np.float64)
    z_all = np.asarray(depths(tracks.frame, tracks.keypoint), dtype=np.float64)
    if uv_all.shape != (len(tracks), 2) or z_all.shape != (len(tracks),):
        raise ValueError(
            f"pixels must return [{len(tracks)} x 2] and depths [{len(tracks)}], got {uv_all.shape} and {z_all.shape}"
        )
    z_all = np.where(np.isfinite(z_all) & (z_all > 0), z_all, 0.0)
    usable = np.all(np.isfinite(uv_all), axis=1)
    order = np.flatnonzero(usable)[np.argsort(frame_all[usable], kind="stable")]
    frame_s, track_s = frame_all[order], tracks.track[order].astype(np.int64)
    uv_s, z_s = uv_all[order], z_all[order]

    cam_from_world = _invert(world_from_cam)
    done = np.zeros(n, dtype=bool)
    optimised = np.zeros(n, dtype=bool)
    stride = config.window - config.overlap
    starts = [0]
    while starts[-1] + config.window < n:
        starts.append(starts[-1] + stride)

    used_obs = np.zeros(len(order), dtype=bool)
    pixel_error = np.full(len(tracks), np.nan)
    used_tracks = np.zeros(max(tracks.num_tracks, 1), dtype=bool)
    initial_cost = final_cost = 0.0
    num_windows = total_iterations = 0
    probed = False
    for s in starts:
        e = min(s + config.window, n)
        lo, hi = np.searchsorted(frame_s, [s, e])
        held = done[s:e] | fixed_mask[s:e]
        if not held.any():
            held[0] = True
        # the probe looks at the first window that moves at least as fast as the whole sequence, once
        probe_check = None if probed else _probe_check(probe, shutter, s, e)
        probed |= probe_check is not None
        window_factors = None
        if pose_factors is not None and len(pose_factors):
            inside = (pose_factors.a >= s) & (pose_factors.a < e) & (pose_factors.b >= s) & (pose_factors.b < e)
            window_factors = pose_factors.subset(inside)
            window_factors.a -= s
            window_factors.b -= s
        window = _solve_window(
            s, e, held, frame_s[lo:hi], track_s[lo:hi], uv_s[lo:hi], z_s[lo:hi], cam_from_world, intrinsics, config,
            window_factors, None if shutter is None else shutter.window(s, e),
            probe_check,
        )
        done[s:e] = True
        if window is None:
            continue
        new_poses, free, obs_used, track_ids, cost0, cost1, iterations, readout, pixel_px = window
        pixel_error[order[lo:hi][obs_used]] = pixel_px[obs_used]
        if shutter is not None:
            shutter = shutter.with_readout(readout)
        cam_from_world[s:e] = new_poses
        optimised[s:e] |= free
        used_obs[lo:hi] |= obs_used
        used_tracks[track_ids] = True
        initial_cost += cost0
        final_cost += cost1
        num_windows += 1
        total_iterations += iterations

    refined = world_from_cam.copy()  # frames no window optimised keep their input bit for bit
    refined[optimised] = _invert(cam_from_world[optimised])
    result = BundleResult(
        world_from_cam=refined,
        initial_cost=initial_cost,
        final_cost=final_cost,
        num_observations=int(used_obs.sum()),
        num_tracks=int(used_tracks.sum()) if tracks.num_tracks else 0,
        seconds=time.perf_counter() - start_time,
        num_windows=num_windows,
        iterations=total_iterations,
        readout_s=None if shutter is None else float(shutter.readout_s),
        pixel_error_px=pixel_error,
    )
    logger.info(
        "bundle_adjust: %d frames, %d windows, %d observations, %d tracks, cost %.4g -> %.4g in %.2f s%s",
        n, num_windows, result.num_observations, result.num_tracks, initial_cost, final_cost, result.seconds,
        "" if shutter is None else f"; rolling-shutter readout {1000 * shutter.readout_s:.1f} ms",
    )  # fmt: skip
    return result


def _probe_check(probe: ReadoutProbe | None, shutter: RollingShutter | None, s: int, e: int,
                 ) -> tuple[int, Callable[[float], float], float] | None:
    """The readout probe of window [s, e) for :func:`_levenberg_marquardt`, or None where there is none or the
    window moves slower (median angular speed) than the whole sequence."""
    if probe is None or probe.iterations <= 0 or shutter is None or not shutter.estimate:
        return None
    speed = np.linalg.norm(shutter.velocity[:, :3], axis=1)
    if np.median(speed[s:e]) < np.median(speed):
        return None
    return probe.iterations, lambda readout: shutter.with_readout(readout).shift_px(probe.focal_px), probe.min_shift_px


def _solve_window(s, e, held, frame, track, uv, z, cam_from_world, intrinsics, config: BundleConfig,
                  factors: PoseFactors | None = None, shutter: RollingShutter | None = None, probe=None):
    """Optimise frames [s, e) (``held`` [e-s] bool frames fixed) on the observations given (all inside
    the window). Returns (cam_from_world [e-s x 4 x 4], free [e-s] bool, used [O] bool, track ids used, initial cost,
    final cost, iterations, readout, reprojection error [O] px), or None when nothing in the window can be optimised."""
    local = frame - s
    k = intrinsics[frame]
    poses = cam_from_world[s:e]
    world_from_cam = _invert(poses)
    keep = np.ones(len(frame), dtype=bool)
    for attempt in range(4):  # dropping observations can shorten tracks below min_length: re-filter
        keep = _track_filter(track, keep, z, held[local], config.min_track_length)
        if not keep.any():
            logger.debug("window [%d, %d): no usable tracks", s, e)
            return None
        ids, point_of = np.unique(track[keep], return_inverse=True)
        points = _initial_points(point_of, len(ids), uv[keep], z[keep], k[keep], world_from_cam[local[keep]])
        cam = poses[local[keep]]
        pz = np.einsum("oj,oj->o", cam[:, 2, :3], points[point_of]) + cam[:, 2, 3]
        bad = pz < MIN_POINT_DEPTH_M  # the initial point is behind (or at) this camera
        if not bad.any() or attempt == 3:
            break
        keep[np.flatnonzero(keep)[bad]] = False
    obs_frames = np.unique(local[keep])
    free = np.zeros(e - s, dtype=bool)
    free[obs_frames] = True
    free &= ~held
    if not free.any():
        return None
    if factors is not None:
        factors = factors.subset(free[factors.a] | free[factors.b])
    problem = _WindowProblem(poses, free, local[keep], point_of, uv[keep], z[keep], k[keep], points, config, factors,
                             shutter)
    cost0 = problem.cost(problem.x0, config)
    if config.solver == "lm":
        x, iterations, reason = _levenberg_marquardt(problem, config, probe)
    else:
        sol = least_squares(
            problem.residuals,
            problem.x0,
            jac=problem.jacobian,
            method="trf",
            x_scale="jac",
            loss=config.loss,
            f_scale=config.loss_scale,
            max_nfev=config.max_iterations,
            tr_solver="lsmr",
        )
        x, iterations, reason = sol.x, int(sol.nfev), str(sol.message)
    cost1 = problem.cost(x, config)
    logger.debug(
        "window [%d, %d): %d free frames, %d obs, %d tracks, cost %.4g -> %.4g (%d iterations, %s)",
        s, e, int(free.sum()), int(keep.sum()), len(ids), cost0, cost1, iterations, reason,
    )  # fmt: skip
    pixel_px = np.full(len(frame), np.nan)
    pixel_px[keep] = np.linalg.norm(problem.evaluate(x)[:, :2], axis=1) * config.pixel_sigma
    return problem.poses(x), free, keep, ids, cost0, cost1, iterations, problem.readout, pixel_px


def _initial_points(point_of, num_points, uv, z, k, world_from_cam):
    """[num_points x 3] world points: the mean of each point's depth-lifted observations (those with z > 0)."""
    d = z > 0
    cam = lift(uv[d], z[d], k[d])
    wfc = world_from_cam[d]
    world = np.einsum("oij,oj->oi", wfc[:, :3, :3], cam) + wfc[:, :3, 3]
    count = np.bincount(point_of[d], minlength=num_points)
    sums = np.stack([np.bincount(point_of[d], world[:, c], minlength=num_points) for c in range(3)], 1)
    return sums / np.maximum(count, 1)[:, None]


def _track_filter(track, keep, z, held_obs, min_length):
    """[O] bool: observations of tracks that (among ``keep``) have >= min_length observations, at least
    one with depth and at least one in a free frame."""
    out = np.zeros(len(track), dtype=bool)
    if not keep.any():
        return out
    ids, inv = np.unique(track[keep], return_inverse=True)
    length = np.bincount(inv, minlength=len(ids))
    with_depth = np.bincount(inv, weights=(z[keep] > 0), minlength=len(ids)) > 0
    in_free = np.bincount(inv, weights=~held_obs[keep], minlength=len(ids)) > 0
    good = (length >= min_length) & with_depth & in_free
    out[np.flatnonzero(keep)] = good[inv]
    return out
