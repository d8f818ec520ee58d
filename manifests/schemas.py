"""Explicit pyarrow schemas, one per manifest kind.

Conventions shared by every manifest:
- Poses are 4x4 float64 matrices acting on column vectors, stored row-major as a fixed-size list of 16
  values, and named ``a_from_b`` (``world_from_cam`` maps camera coordinates to world coordinates).
- Intrinsics ``fx fy cx cy`` use the ETH3D pixel convention: (0, 0) is the centre of the top-left pixel.
  COLMAP's convention puts that centre at (0.5, 0.5); converting is the exporter's job.
- Depth images store ``metres * depth_scale`` (ETH3D and TUM: 5000), 0 meaning invalid.
- Paths are absolute POSIX strings.
"""

from __future__ import annotations

import pyarrow as pa

#: Bumped whenever any schema below changes incompatibly; files with a newer version are refused.
SCHEMA_VERSION = 2  # 2: lens distortion in frames; pose kinds; rotation and trivial-reference evaluation; features, pairs, quality

MATRIX4 = pa.list_(pa.float64(), 16)

SEQUENCES = pa.schema(
    [
        pa.field("name", pa.string(), nullable=False),
        pa.field("dataset", pa.string(), nullable=False),
        pa.field("split", pa.string(), nullable=False),  # "train", "test" or "unknown"
        pa.field("source", pa.string(), nullable=False),  # folder the sequence was read from
        pa.field("num_frames", pa.int32(), nullable=False),
        pa.field("width", pa.int32()),
        pa.field("height", pa.int32()),
        pa.field("fx", pa.float64()),
        pa.field("fy", pa.float64()),
        pa.field("cx", pa.float64()),
        pa.field("cy", pa.float64()),
        pa.field("depth_scale", pa.float64()),
        pa.field("has_ground_truth", pa.bool_(), nullable=False),
        pa.field("status", pa.string(), nullable=False),  # "ok" or "failed"
        pa.field("error", pa.string()),  # why it failed, naming the file; null when ok
        # The colour-to-depth offset estimated from the frames' edges (null when not estimated), in m and deg,
        # and whether it was applied to the depth, and why (stages.ingest.depth_calibration).
        pa.field("depth_offset_estimate", MATRIX4),
        pa.field("depth_offset_m", pa.float64()),
        pa.field("depth_offset_deg", pa.float64()),
        pa.field("depth_registration", pa.string()),
    ]
)

FRAMES = pa.schema(
    [
        pa.field("sequence", pa.string(), nullable=False),
        pa.field("index", pa.int32(), nullable=False),  # 0-based, in time order
        pa.field("timestamp", pa.float64(), nullable=False),  # of the colour image, seconds
        pa.field("rgb_path", pa.string(), nullable=False),
        pa.field("depth_path", pa.string(), nullable=False),
        pa.field("depth_timestamp", pa.float64(), nullable=False),
        pa.field("width", pa.int32(), nullable=False),
        pa.field("height", pa.int32(), nullable=False),
        pa.field("fx", pa.float64(), nullable=False),
        pa.field("fy", pa.float64(), nullable=False),
        pa.field("cx", pa.float64(), nullable=False),
        pa.field("cy", pa.float64(), nullable=False),
        pa.field("depth_scale", pa.float64(), nullable=False),
        pa.field("gt_world_from_cam", MATRIX4),  # null where no ground truth covers the frame
    # OpenCV plumb-bob lens distortion of the colour image (k1 k2 p1 p2 k3); null when the images are
    # undistorted or the dataset does not say.
    pa.field("k1", pa.float64()),
    pa.field("k2", pa.float64()),
    pa.field("p1", pa.float64()),
    pa.field("p2", pa.float64()),
    pa.field("k3", pa.float64()),
    # The colour_from_depth offset the depth is re-registered with when it is read (stages.common.rgbd.load_depth):
    # estimated by ingest (stages.ingest.depth_calibration); null when the depth is used as stored.
    pa.field("colour_from_depth", MATRIX4),
    ]
)

DISTORTION_FIELDS = ("k1", "k2", "p1", "p2", "k3")
DEPTH_OFFSET_COLUMNS = ("depth_offset_estimate", "depth_offset_m", "depth_offset_deg", "depth_registration")

POSES = pa.schema(
    [
        pa.field("sequence", pa.string(), nullable=False),
        pa.field("frame_index", pa.int32(), nullable=False),
        pa.field("timestamp", pa.float64(), nullable=False),
        pa.field("world_from_cam", MATRIX4, nullable=False),
        pa.field("method", pa.string(), nullable=False),  # e.g. "syncmatch", "gt", "colmap"
        pa.field("pass", pa.int16(), nullable=False),  # estimator pass (0 before fine-tuning)
        pa.field("confidence", pa.float32()),  # per-frame confidence in [0, 1], null if unknown
    # How the pose was obtained: "registered" (synchronized from accepted pairs), "interpolated" (a frame
    # no pair registered, posed between its neighbours), "bridged" (a component joined by a weak edge);
    # null when the method does not say (ground truth, other tools).
    pa.field("pose_kind", pa.string()),
    ]
)

POSE_KINDS = ("registered", "interpolated", "bridged")

EVALUATIONS = pa.schema(
    [
        pa.field("sequence", pa.string(), nullable=False),
        pa.field("method", pa.string(), nullable=False),
        pa.field("pass", pa.int16()),
        pa.field("trajectory", pa.string()),  # file or manifest the estimate came from
        pa.field("num_frames", pa.int32(), nullable=False),  # frames with usable ground truth
        pa.field("num_estimated", pa.int32(), nullable=False),  # of those, frames with an estimate
        pa.field("ate_se3_cm", pa.float64()),
        pa.field("ate_sim3_cm", pa.float64()),
        pa.field("sim3_scale", pa.float64()),
        pa.field("rpe_trans_cm", pa.float64()),  # per-frame relative translation error, RMSE
        pa.field("rpe_rot_deg", pa.float64()),  # per-frame relative rotation error, RMSE
    pa.field("rot_err_mean_deg", pa.float64()),  # absolute rotation error after one rotation alignment
    pa.field("rot_err_median_deg", pa.float64()),
    pa.field("trivial_ate_cm", pa.float64()),  # SE(3) ATE of a camera that never moves (RMS spread of gt)
    pa.field("trivial", pa.bool_()),  # the ATE is not clearly below the trivial reference
    # clock check: the offset added to the estimate's timestamps that gives the lowest mean rotation error
    pa.field("clock_offset_s", pa.float64()),
    pa.field("rot_err_mean_at_clock_offset_deg", pa.float64()),
        pa.field("success", pa.bool_(), nullable=False),
        pa.field("error", pa.string()),  # why it could not be evaluated, null when it was
    ]
)

FEATURES = pa.schema(
    [
        pa.field("sequence", pa.string(), nullable=False),
        pa.field("frame_index", pa.int32(), nullable=False),
        pa.field("backend", pa.string(), nullable=False),  # "rootsift" or "syncmatch"
        pa.field("store", pa.string(), nullable=False),  # folder of the sequence's feature arrays
        pa.field("offset", pa.int64(), nullable=False),  # first row of this frame in the store's arrays
        pa.field("num_keypoints", pa.int32(), nullable=False),  # keypoints lifted to 3D (rows in the store)
        pa.field("num_detected", pa.int32(), nullable=False),  # keypoints found before depth lifting
        pa.field("detect_threshold", pa.float32()),  # detector threshold the frame ended with (rootsift)
    ]
)

PAIRS = pa.schema(
    [
        pa.field("sequence", pa.string(), nullable=False),
        pa.field("i", pa.int32(), nullable=False),
        pa.field("j", pa.int32(), nullable=False),  # i < j
        pa.field("cam_i_from_cam_j", MATRIX4, nullable=False),
        pa.field("kind", pa.string(), nullable=False),  # "window", "all", "retrieval", "loop"
        pa.field("method", pa.string(), nullable=False),  # "features" or "geometric"
        pa.field("step", pa.string(), nullable=False),  # "match" (first registration) or "gart" (re-matched)
        pa.field("pass", pa.int16(), nullable=False),
        pa.field("num_matches", pa.int32(), nullable=False),
        pa.field("num_inliers", pa.int32(), nullable=False),
        pa.field("inlier_ratio", pa.float32(), nullable=False),
        pa.field("residual_m", pa.float32()),  # median 3D residual of the inliers, metres
        pa.field("confidence", pa.float32(), nullable=False),  # synchronization weight (0 = not an edge)
        pa.field("accepted", pa.bool_(), nullable=False),
        pa.field("reason", pa.string()),  # why a pair was rejected; null when accepted
        pa.field("match_offset", pa.int64()),  # first inlier match of the pair in the matches store
        pa.field("match_count", pa.int32()),  # inlier matches stored (keypoint index pairs)
    ]
)

QUALITY = pa.schema(
    [
        pa.field("sequence", pa.string(), nullable=False),
        pa.field("method", pa.string(), nullable=False),
        pa.field("pass", pa.int16(), nullable=False),
        pa.field("num_frames", pa.int32(), nullable=False),
        pa.field("min_pairs", pa.int32(), nullable=False),  # the k of share_with_min_pairs
        pa.field("share_with_min_pairs", pa.float64(), nullable=False),  # frames with >= k accepted pairs
        pa.field("median_residual_m", pa.float64()),  # median pair translation residual after sync
        pa.field("median_residual_deg", pa.float64()),  # median pair rotation residual after sync
        pa.field("loops_proposed", pa.int32(), nullable=False),
        pa.field("loops_accepted", pa.int32(), nullable=False),
        pa.field("loops_rejected", pa.int32(), nullable=False),
        pa.field("pairs_dropped_by_sync", pa.int32(), nullable=False),  # inconsistent with the solution
        pa.field("pairs_rejected_by_depth", pa.int32()),  # long pairs their depth maps contradict (sync stage)
        pa.field("short_pair_breaks", pa.int32()),  # frame boundaries whose every short pair the poses contradict
        pa.field("components", pa.int32(), nullable=False),  # before bridging
        pa.field("frames_interpolated", pa.int32(), nullable=False),
        pa.field("depth_agreement", pa.float64()),  # median dense depth consistency of frames apart (0-1)
        pa.field("refinement", pa.string()),  # what refinement was kept, e.g. "bundle" or "none"
        pa.field("refinement_gain", pa.float64()),  # held-out residual before / after (> 1 = helped)
        pa.field("poses_from_pass", pa.int16()),  # the pass whose poses were kept (a later pass may keep earlier ones)
        # Pass choice (pass >= 1): the kept and the other pass's score under pass_choice_signal, lower is better:
        # "odometry" = RMS displacement (m) from dense RGB-D odometry, "depth" = mean relative depth residual.
        pa.field("depth_residual", pa.float64()),
        pa.field("depth_residual_rejected", pa.float64()),
        pa.field("pass_choice_signal", pa.string()),
        pa.field("runtime_s", pa.float64()),
        pa.field("likely_failed", pa.bool_(), nullable=False),
        pa.field("reason", pa.string()),  # why it is likely failed; null otherwise
        # Dense joint refinement and self-calibration (stages.refine.joint); null when it did not run.
        pa.field("refinement_reason", pa.string()),  # why the kept refinement won (held-aside, depth residual)
        pa.field("calib_offset_m", pa.float64()),  # |t| of colour_from_depth
        pa.field("calib_offset_deg", pa.float64()),  # its rotation angle
        pa.field("calib_colour_from_depth", MATRIX4),  # the estimated rigid offset (depth camera -> colour camera)
        pa.field("calib_depth_scale", pa.float64()),  # world metres per sensor metre
        pa.field("calib_time_offset_s", pa.float64()),  # depth image taken at its timestamp + this
        pa.field("calib_readout_s", pa.float64()),  # the colour camera's rolling-shutter readout (kept bundle)
        # Keypoint fine-tuning (pass >= 1, rootsift): the sequence's held-aside frame pairs, never trained on,
        # registered with plain RootSIFT and with the adapted descriptors (median inliers / inlier residual).
        pa.field("adapt_holdout_pairs", pa.int32()),
        pa.field("adapt_inliers_rootsift", pa.float64()),
        pa.field("adapt_inliers_adapted", pa.float64()),
        pa.field("adapt_residual_rootsift_m", pa.float64()),
        pa.field("adapt_residual_adapted_m", pa.float64()),
    ]
)

CHECKPOINTS = pa.schema(
    [
        pa.field("label", pa.string(), nullable=False),  # e.g. "train" or "syncmatch-pass1" (fine-tuned for pass 1)
        pa.field("path", pa.string(), nullable=False),  # the backbone checkpoint file (syncmatch.load_checkpoint)
        pa.field("sha256", pa.string(), nullable=False),  # of that file
        pa.field("parent", pa.string(), nullable=False),  # checkpoint it was trained from, or "random"
        pa.field("parent_sha256", pa.string()),  # null for "random"
        pa.field("steps", pa.int32(), nullable=False),  # optimizer steps taken
        pa.field("data_fingerprint", pa.string(), nullable=False),  # of the frames it drew clips from
        pa.field("sequences", pa.list_(pa.string()), nullable=False),
        pa.field("num_frames", pa.int64(), nullable=False),  # frames available to the clip sampler
        pa.field("final_loss", pa.float64()),  # mean training loss of the last (up to) 10 steps
        pa.field("heldout_loss", pa.float64()),  # loss on held-aside clips at the end; null if none
        pa.field("height", pa.int32(), nullable=False),  # training resolution
        pa.field("width", pa.int32(), nullable=False),
        pa.field("views", pa.int32(), nullable=False),
        pa.field("batch", pa.int32(), nullable=False),
        pa.field("lr", pa.float64(), nullable=False),
        pa.field("seed", pa.int64(), nullable=False),
        pa.field("device", pa.string(), nullable=False),
        pa.field("train_seconds", pa.float64(), nullable=False),  # wall time of the steps, all sessions
        pa.field("created_at", pa.string(), nullable=False),  # UTC, ISO 8601
    ]
)

#: Nullable columns added to a kind within the current schema version: files written before read them as
#: null instead of being refused (a full version bump would make every run directory re-ingest).
ADDED_COLUMNS: dict[str, frozenset[str]] = {
    "quality": frozenset({"depth_agreement", "pairs_rejected_by_depth", "short_pair_breaks", "poses_from_pass",
                          "depth_residual", "depth_residual_rejected",
                          "pass_choice_signal",
                          "refinement_reason", "calib_offset_m", "calib_offset_deg", "calib_colour_from_depth",
                          "calib_depth_scale", "calib_time_offset_s", "calib_readout_s",
                          # keypoint fine-tuning's held-aside check
                          "adapt_holdout_pairs", "adapt_inliers_rootsift", "adapt_inliers_adapted",
                          "adapt_residual_rootsift_m", "adapt_residual_adapted_m"}),
    "evaluations": frozenset({"clock_offset_s", "rot_err_mean_at_clock_offset_deg"}),
    "frames": frozenset({"colour_from_depth"}),
    "sequences": frozenset(DEPTH_OFFSET_COLUMNS)}

#: Every manifest kind by name. Later stages register theirs with :func:`register_schema`.
SCHEMAS: dict[str, pa.Schema] = {
    "sequences": SEQUENCES,
    "frames": FRAMES,
    "poses": POSES,
    "evaluations": EVALUATIONS,
    "features": FEATURES,
    "pairs": PAIRS,
    "quality": QUALITY,
    "checkpoints": CHECKPOINTS,
}


def register_schema(kind: str, schema: pa.Schema) -> None:
    """Add a manifest kind (features, pairs, checkpoints, ...); re-registering must be identical."""
    existing = SCHEMAS.get(kind)
    if existing is not None and not existing.equals(schema):
        raise ValueError(f"manifest kind {kind!r} is already registered with a different schema")
    SCHEMAS[kind] = schema


def schema_for(kind: str) -> pa.Schema:
    """The schema of a manifest kind; raises KeyError naming the known kinds."""
    try:
        return SCHEMAS[kind]
    except KeyError:
        raise KeyError(f"unknown manifest kind {kind!r}; known: {sorted(SCHEMAS)}") from None
