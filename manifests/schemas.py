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
SCHEMA_VERSION = 1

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
    ]
)

POSES = pa.schema(
    [
        pa.field("sequence", pa.string(), nullable=False),
        pa.field("frame_index", pa.int32(), nullable=False),
        pa.field("timestamp", pa.float64(), nullable=False),
        pa.field("world_from_cam", MATRIX4, nullable=False),
        pa.field("method", pa.string(), nullable=False),  # e.g. "syncmatch", "gt", "colmap"
        pa.field("pass", pa.int16(), nullable=False),  # estimator pass (0 before fine-tuning)
        pa.field("confidence", pa.float32()),  # per-frame confidence in [0, 1], null if unknown
    ]
)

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
        pa.field("success", pa.bool_(), nullable=False),
        pa.field("error", pa.string()),  # why it could not be evaluated, null when it was
    ]
)

#: Every manifest kind by name. Later stages register theirs with :func:`register_schema`.
SCHEMAS: dict[str, pa.Schema] = {
    "sequences": SEQUENCES,
    "frames": FRAMES,
    "poses": POSES,
    "evaluations": EVALUATIONS,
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
