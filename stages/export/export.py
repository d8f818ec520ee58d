"""Export one sequence's poses in a downstream format (see :class:`ExportFormat`)."""

from __future__ import annotations

import logging
from pathlib import Path

import pyarrow as pa

from .colmap import write_colmap
from .config import ExportFormat  # defined there (no pycolmap); re-exported
from .inputs import join_frames_and_poses
from .mesh import MeshConfig, write_mesh
from .nerfstudio import write_nerfstudio
from .scannet import write_scannet
from .tum import write_tum

logger = logging.getLogger("syncpose.export")


def export_sequence(
    fmt: ExportFormat,
    frames: pa.Table,
    poses: pa.Table,
    out_dir: Path,
    runtime_s: float | None = None,
    mesh: MeshConfig | None = None,
    seed: int = 0,
) -> list[Path]:
    """Write the poses of one sequence in ``fmt`` under ``out_dir``; returns the files written.

    Layouts (``<seq>`` is the sequence name):
      - tum: ``<seq>.txt`` (TUM ``timestamp tx ty tz qx qy qz qw``, world_from_cam) and, with
        ``runtime_s``, ``<seq>_runtime.txt`` (seconds) -- the ETH3D SLAM submission files.
      - colmap: ``<seq>/sparse/0/*.bin`` and ``<seq>/sparse_text/*.txt`` (PINHOLE, cx/cy + 0.5,
        cam_from_world), ``<seq>/colmap_README.txt`` naming the folder image names are relative to.
      - nerfstudio: ``<seq>/transforms.json`` (OpenGL camera-to-world, depth paths, depth scale).
      - scannet: ``<seq>/pose/<frame index>.txt`` and ``<seq>/intrinsic/{intrinsic,extrinsic}_{color,depth}.txt``.
      - mesh: ``<seq>.ply`` (TSDF-fused coloured triangle mesh, settings ``mesh``; interpolated frames left
        out) and ``<seq>_preview.png`` (see :mod:`stages.export.mesh`).
      - rerun: ``<seq>.rrd`` (camera path, pinhole cameras with images, fused points; needs rerun-sdk).

    Frames without a pose are skipped (and logged). ``runtime_s`` is only used by the TUM format.

    Args:
        frames: FRAMES table of one sequence.
        poses: POSES table of the same sequence, one method and pass.

    Raises:
        ValueError: tables that do not fit together (see ``join_frames_and_poses``), no pose at all,
            or data the format cannot hold (e.g. per-frame intrinsics for ScanNet).
    """
    fmt = ExportFormat(fmt)
    posed = join_frames_and_poses(frames, poses)
    if len(posed) == 0:
        raise ValueError(f"{posed.sequence}: no frame has a pose, nothing to export as {fmt.value}")
    out_dir = Path(out_dir)
    if fmt is ExportFormat.TUM:
        return write_tum(posed, out_dir, runtime_s)
    if fmt is ExportFormat.COLMAP:
        return write_colmap(posed, out_dir)
    if fmt is ExportFormat.NERFSTUDIO:
        return write_nerfstudio(posed, out_dir)
    if fmt is ExportFormat.MESH:
        return write_mesh(frames, poses, out_dir, mesh)
    if fmt is ExportFormat.RERUN:
        from .rerun_export import write_rerun  # rerun-sdk is optional: imported only when asked for

        return write_rerun(frames, poses, out_dir, seed=seed)
    return write_scannet(posed, out_dir, frame_indices=frames.column("index").to_pylist())
