"""Settings of the refine stage (bundle adjustment, the dense joint refinement, the stage's choice), in a
module of their own so that reading or building them does not import scipy."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

LOSSES = ("linear", "huber", "soft_l1", "cauchy")
ODOMETRY_METHODS = ("hybrid", "point_to_plane", "lower_closure", "both")
SOLVERS = ("lm", "scipy")


@dataclass(frozen=True)
class BundleConfig:
    """Settings of :func:`bundle_adjust` (see the module docstring for the model)."""

    window: int = 40  # frames optimised together
    overlap: int = 10  # frames shared with the previous window (held fixed there as the gauge)
    pixel_sigma: float = 1.0  # reprojection noise, px
    depth_sigma_base_m: float = 0.005
    depth_sigma_quadratic: float = 0.003  # sigma_z = base + quadratic * z^2 (z in m, sigma in m)
    loss: str = "huber"  # robust loss on the normalised residual blocks: one of LOSSES
    loss_scale: float = 2.0  # residual norm (in sigmas) where the robust loss starts to bend
    max_iterations: int = 20  # LM iterations per window (scipy: residual evaluations)
    min_track_length: int = 2  # observations a track needs inside a window to take part
    solver: str = "lm"  # one of SOLVERS
    function_tolerance: float = 1e-6  # stop when an accepted step lowers the cost by less than this fraction
    factor_loss_scale: float = 3.0  # where the robust loss bends for relative-pose factors (whitened norm)
    frame_sigma_px: float = 0.0  # an error shared by all of a frame's keypoints (0: none; see the docstring)
    # Point passes after each accepted LM step: every track point re-solved with the poses held (its own damped
    # Gauss-Newton step, kept where it lowers that point's cost), like Ceres' inner iterations (0: none).
    point_passes: int = 0

    def __post_init__(self) -> None:
        if self.window < 2:
            raise ValueError(f"window must be >= 2 frames, got {self.window}")
        if not 0 <= self.overlap < self.window:
            raise ValueError(f"overlap must be in [0, window), got {self.overlap} with window {self.window}")
        if self.pixel_sigma <= 0 or self.depth_sigma_base_m <= 0 or self.depth_sigma_quadratic < 0:
            raise ValueError("pixel_sigma and depth_sigma_base_m must be > 0, depth_sigma_quadratic >= 0")
        if self.loss not in LOSSES:
            raise ValueError(f"loss must be one of {LOSSES}, got {self.loss!r}")
        if self.solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {self.solver!r}")
        if self.frame_sigma_px < 0:
            raise ValueError(f"frame_sigma_px must be >= 0, got {self.frame_sigma_px}")
        if self.point_passes < 0:
            raise ValueError(f"point_passes must be >= 0, got {self.point_passes}")
        if self.loss_scale <= 0 or self.max_iterations < 1 or self.min_track_length < 2:
            raise ValueError("loss_scale must be > 0, max_iterations >= 1, min_track_length >= 2")


def _refine_bundle() -> BundleConfig:
    """The refine stage's bundle settings. Chosen on the 18 sequences of the accuracy benchmark (every synthetic
    family, the real-like ones, the sparse keyframes and the TUM sample) once the tracks stopped losing most
    observations (docs/refinement.md, "Tracks"): 200-frame windows and a Cauchy loss as before, and keypoints
    trusted to 0.3 px with the loss bending at 1 sigma (the bundle adjustment alone on TUM: 1.84 cm; with the
    earlier 1 px and 2 sigma 1.89 cm, and worse on most synthetic sequences)."""
    return BundleConfig(window=200, overlap=50, loss="cauchy", pixel_sigma=0.3, loss_scale=1.0,
                        max_iterations=8)


@dataclass
class JointConfig:
    """Settings of :func:`joint_adjust` (see the module docstring for the model and the weights)."""

    # windows, noise model and robust loss; the refine stage passes its own bundle settings here
    bundle: BundleConfig = field(default_factory=_refine_bundle)
    dense_weight: float = 1.0
    dense_points_per_edge: float = 100.0  # an edge direction weighs at most this many independent points
    dense_samples: int = 300  # depth pixels sampled per frame (regular grid over the valid ones)
    dense_loss_scale: float = 2.0  # in sigmas
    depth_decimation: int = 2  # depth maps are kept at 1/decimation resolution for the association
    normal_radius: int = 2  # normals from a (2r+1)^2 box-smoothed depth map, differences over +-r pixels
    max_association_m: float = 0.08
    max_normal_angle_deg: float = 30.0
    min_depth_m: float = 0.2
    max_depth_m: float = 5.0
    # The rigid colour_from_depth offset: off by default. Only rotation between frames about varied axes makes it
    # observable (between close frames the depth cameras move almost as the colour cameras do); on the TUM
    # sample (registered depth) it came out at an implausible 45 mm / 2.4 deg. See docs/refinement.md.
    estimate_offset: bool = False
    estimate_scale: bool = False  # not observable on its own (module docstring); off: s stays at 1
    estimate_time_offset: bool = True
    calibration_sigma_deg: float = 1.0  # priors: D's rotation, translation, log scale, time offset
    calibration_sigma_m: float = 0.02
    calibration_sigma_scale: float = 0.02
    calibration_sigma_s: float = 0.02
    max_iterations: int = 5  # it starts from the sparse bundle adjustment's poses: most of the gain comes early
    function_tolerance: float = 1e-5
    max_edges_per_frame: int = 4  # dense edges per frame, nearest in time first (the work stays linear)

    def __post_init__(self) -> None:
        if self.dense_weight < 0 or self.dense_points_per_edge <= 0 or self.dense_samples < 10:
            raise ValueError("dense_weight must be >= 0, dense_points_per_edge > 0, dense_samples >= 10")
        if self.depth_decimation < 1 or self.max_association_m <= 0 or self.max_iterations < 1:
            raise ValueError("depth_decimation >= 1, max_association_m > 0 and max_iterations >= 1 are needed")
        if min(self.calibration_sigma_deg, self.calibration_sigma_m, self.calibration_sigma_scale,
               self.calibration_sigma_s) <= 0:
            raise ValueError("calibration prior sigmas must be > 0")

    def prior_sigmas(self) -> np.ndarray:
        """[8] prior sigma per calibration parameter; a parameter not estimated gets a tiny sigma (held)."""
        held = 1e-9
        rot = np.radians(self.calibration_sigma_deg) if self.estimate_offset else held
        trans = self.calibration_sigma_m if self.estimate_offset else held
        scale = self.calibration_sigma_scale if self.estimate_scale else held
        dt = self.calibration_sigma_s if self.estimate_time_offset else held
        return np.array([rot] * 3 + [trans] * 3 + [scale, dt])


@dataclass(frozen=True)
class OdometryConfig:
    """Settings of :func:`stages.refine.odometry.dense_odometry` (see its module docstring)."""

    # Between registered frames 1, 2 and 4 registered frames apart, with both terms (each weighted by its own
    # closure at closure_ratio 2.47 = 3.5 / sqrt 2: the two sets weigh what one set did at 3.5). Chosen on the
    # accuracy benchmark's 17 synthetic sequences and the TUM sample (docs/refinement.md, "Both odometry terms").
    gaps: tuple[int, ...] = (1, 2, 4)  # odometry between registered frames this many registered frames apart
    method: str = "both"  # one of ODOMETRY_METHODS (stages.refine.odometry's docstring)
    # Coarse to fine, from the synchronized poses, whose steps can be a few % short: with 10 and 5 at the two
    # coarse levels the hybrid term stopped short (docs/refinement.md, "The odometry's coarse iterations and
    # resolution"); more at the finest level, which costs most, gained little ([20, 10, 5]: -2.0% against -1.8%).
    iterations_per_level: tuple[int, ...] = (20, 10, 3)
    max_depth_diff_m: float = 0.07  # correspondence threshold of the depth term
    min_depth_m: float = 0.2
    max_depth_m: float = 4.0
    max_width: int = 320  # wider images are aligned as block means (640 x 480: 2 x 2), 4x less work; 0 = never
    min_overlap: float = 0.3  # share of the source's valid depth pixels that must support the alignment
    max_change_m: float = 0.05  # a result that moves the synchronized relative pose further is refused
    max_change_deg: float = 3.0
    closure_ratio: float = 2.47  # per-axis noise of an edge = median triangle closure / this (0: fixed weights)
    min_triangles: int = 10  # fewer closed triangles: the fixed weights below
    min_noise_m: float = 2e-4  # the closure's noise estimate is clamped to [min_noise_m, max_noise_m]
    max_noise_m: float = 5e-3
    points_per_edge: float = 150.0  # fixed weights: an edge weighs as this many independent points ...
    sigma_m: float = 0.01  # ... of this noise (docs/refinement.md)
    time_align: bool = False  # move the factors to the colour camera's times (stages.refine.factor_timing)
    max_time_offset_s: float = 0.05  # searched for the depth images' unknown offset, in steps of
    time_offset_step_s: float = 0.002
    time_offset_min_gain: float = 0.02  # kept when the factors then agree with the poses this much better

    def __post_init__(self) -> None:
        if not self.gaps or min(self.gaps) < 1 or not self.iterations_per_level:
            raise ValueError("odometry gaps must be >= 1 and iterations_per_level non-empty")
        if self.method not in ODOMETRY_METHODS:
            raise ValueError(f"odometry method must be one of {ODOMETRY_METHODS}, got {self.method!r}")
        if self.points_per_edge <= 0 or self.sigma_m <= 0 or not 0 <= self.min_overlap <= 1:
            raise ValueError("points_per_edge and sigma_m must be > 0, min_overlap in [0, 1]")
        if self.closure_ratio < 0 or not 0 < self.min_noise_m <= self.max_noise_m:
            raise ValueError("closure_ratio must be >= 0 and 0 < min_noise_m <= max_noise_m")
        if self.max_time_offset_s < 0 or self.time_offset_step_s <= 0:
            raise ValueError("max_time_offset_s must be >= 0 and time_offset_step_s > 0")


@dataclass
class RefineConfig:
    """method: ``bundle`` or ``none``; holdout_fraction of the tracks scores the result; min_gain: the
    relative drop of the held-aside error needed to keep the refined poses; check: ``pixels`` (held
    tracks triangulated from their pixels only: independent of the depth's errors), ``depth`` (held
    observations lifted with their depth and reprojected) or ``both`` (both must drop).

    Defaults chosen on the accuracy benchmark's 17 synthetic sequences and the real TUM sample together
    (docs/refinement.md): windows of 200 frames (40-frame windows held too many frames fixed), a Cauchy
    loss, dense RGB-D odometry between neighbours as relative-pose factors, and the two-sided check with
    ``min_gain`` -0.15: the refined poses are kept unless either held-aside error rises by more than 15%.
    (The odometry pulls the poses a little away from the tracks' own optimum, which moves their held-aside
    errors by a few percent either way while the ATE drops by a quarter: with gap 4, covered_gap's pixel error
    rose 3.2% while its ATE fell 37%; a 2% gain was required while the tracks lost most observations, -1%
    until 2026-12-23, -5% until 2026-12-24. Refused at 5%, with the pixel error up 7-12.5%, the bundle
    adjustment was the best candidate all four times: real_low_texture 0.63 cm against 1.38 for the candidate
    kept instead, the long loops of 1,000 and 2,000 frames 1.75 / 0.95 / 1.44 cm against 1.94 / 0.97 / 2.26;
    docs/refinement.md, "The held-aside tolerance".)"""

    method: str = "bundle"
    bundle: BundleConfig = field(default_factory=_refine_bundle)
    holdout_fraction: float = 0.15
    min_gain: float = -0.15  # kept unless a held-aside error rises by more than 15% (docs/refinement.md)
    check: str = "both"
    max_step_change_m: float = 0.05  # between consecutive registered frames: the refinement may change the
    max_step_change_ratio: float = 0.5  # relative translation by at most this (+ this share of the step)
    max_step_change_deg: float = 5.0  # and the relative rotation by at most this
    # ... unless the dense odometry between those two frames witnesses the change: every odometry estimate of
    # the step is within those bounds of the refined step and nearer to it than to the synchronized one
    # (real_fast_motion: the two steps refused moved 7.7 and 9.4 cm, each towards the truth, 6.3 -> 2.5 cm)
    step_witness: bool = True
    # Observations whose reprojection error after the bundle adjustment exceeds this many pixels are left out
    # and the bundle adjustment runs again from its poses, as COLMAP filters its observations (0: never). The
    # Cauchy loss down-weights them but does not silence them, and on the suite they pulled the cameras towards
    # less motion (a trajectory 0.3-0.6% small; docs/refinement.md, "Observations far from their points").
    outlier_px: float = 1.0
    # ... and at least this many times the median reprojection error of the observations (0: the pixels alone),
    # so that a sequence whose keypoints are all less precise does not lose most of them (low_texture: 46%)
    outlier_median_ratio: float = 4.0
    outlier_iterations: int = 0  # LM iterations of that second bundle adjustment (0: the bundle's max_iterations)
    # The shared-error and the dense joint candidates adjust only the tracks the filter kept too (False: all of
    # them). On the suite and TUM: TUM 0.995 -> 0.934 cm, real_fast_motion 3.558 -> 3.493, the rest the same
    # within 0.5% (docs/refinement.md, "The other candidates without them").
    filtered_tracks_everywhere: bool = True
    seed: int = 0
    # The dense joint refinement (stages.refine.joint) as a third candidate; kept only when it passes the
    # step guard, does not raise the depth-free held-aside error by more than joint_pixel_tolerance (relative)
    # and lowers the dense depth residual of the kept candidate by joint_min_gain, consistently over frame
    # pairs (paired t statistic <= -joint_min_t).
    odometry_enabled: bool = True  # dense RGB-D odometry factors in the bundle adjustment (stages.refine.odometry)
    # The bundle adjustment again with the keypoints' shared per-frame error (stages.refine.shared_error) when
    # the odometry disagrees with its poses by more than this many times the odometry's own closure (0: never).
    shared_error_ratio: float = 2.0
    # ... tested only where the depth images were taken with the colour ones (timestamps and the odometry's own
    # timing estimate within this): otherwise the odometry carries the motion between the two instants.
    shared_error_max_apart_s: float = 0.001
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    joint_enabled: bool = True
    joint: JointConfig = field(default_factory=JointConfig)
    joint_pixel_tolerance: float = 0.05
    joint_min_gain: float = 0.05  # fast_motion: a 3% drop came with +18% ATE; TUM: 19% with -5% (docs/refinement.md)
    joint_min_t: float = 2.0
    # The colour camera's rolling shutter in the keypoint residuals (stages.refine.rolling_shutter): its readout
    # time is estimated by the bundle adjustment, within [0, max_readout_s], and held in the joint refinement.
    rolling_shutter: bool = True
    max_readout_s: float = 0.05
    # ... and modelled only where that readout moves the top and bottom rows by at least this much at the
    # frames' median angular speed (pixels); below it the plain bundle adjustment is kept, as before
    min_readout_shift_px: float = 0.25
    # The first window's readout is looked at after this many iterations (0: never): below half of
    # min_readout_shift_px there, the shutter's bundle adjustment stops and the plain one runs at once
    readout_probe_iterations: int = 3
    # The tracks' matches per pair (stages.refine.track_source): "sync" (GART's, which lean towards the
    # synchronized poses they were found with) or "match" (the match stage's, found by the descriptors alone,
    # where they hold at least tracks_min_ratio times GART's inliers; GART's otherwise)
    tracks: str = "sync"
    tracks_min_ratio: float = 0.0

    def __post_init__(self) -> None:
        if self.method not in ("bundle", "none"):
            raise ValueError(f"refine method must be 'bundle' or 'none', got {self.method!r}")
        if self.check not in ("pixels", "depth", "both"):
            raise ValueError(f"refine check must be 'pixels', 'depth' or 'both', got {self.check!r}")
        if not 0.0 < self.max_readout_s <= 0.2:
            raise ValueError(f"refine max_readout_s must be in (0, 0.2] s, got {self.max_readout_s}")
        if self.tracks not in ("sync", "match"):
            raise ValueError(f"refine tracks must be 'sync' or 'match', got {self.tracks!r}")
        if self.tracks_min_ratio < 0:
            raise ValueError(f"refine tracks_min_ratio must be >= 0, got {self.tracks_min_ratio}")
        if self.readout_probe_iterations < 0:
            raise ValueError(f"refine readout_probe_iterations must be >= 0, got {self.readout_probe_iterations}")
        if self.outlier_iterations < 0:
            raise ValueError(f"refine outlier_iterations must be >= 0, got {self.outlier_iterations}")
