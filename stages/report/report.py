"""One sequence's part of a run report: its table row and its section (HTML with inlined pictures).

The inputs are the manifests and pictures the other stages wrote (paths given by the caller; a missing
optional one is None): frames, the poses of one label, the estimator's quality verdict, the pairs, the
evaluation row and picture (only where ground truth exists), the mesh preview of an export. Nothing here
needs ground truth except the rows and picture that come from an evaluation.
"""

from __future__ import annotations

import html
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from manifests import column_to_matrices, read_manifest, read_metadata
from stages.common import InputError

from .figures import (
    data_uri,
    jpeg,
    picture,
    read_image,
    shrink,
    signals_figure,
    thumbnail_indices,
    trajectory_figure,
)
from .signals import frame_signals

logger = logging.getLogger("syncpose.report")


@dataclass(frozen=True)
class ReportConfig:
    thumbnails: int = 12  # frames in each sequence's strip (every k-th)
    thumbnail_width: int = 160  # pixels
    picture_width: int = 900  # evaluation and mesh pictures are scaled down to this width


@dataclass(frozen=True)
class SequenceInputs:
    """Where one sequence's data lives; None for what this run does not have."""

    name: str
    frames: Path
    poses: Path
    quality: Path | None = None
    pairs: Path | None = None
    evaluation: Path | None = None
    evaluation_plot: Path | None = None
    mesh_preview: Path | None = None
    mesh: Path | None = None
    recording: Path | None = None

    def files(self) -> list[Path]:
        """Every input file that exists (for fingerprints)."""
        paths = [self.frames, self.poses, self.quality, self.pairs, self.evaluation, self.evaluation_plot,
                 self.mesh_preview, self.mesh, self.recording]
        return [p for p in paths if p is not None and p.exists()]


def _opt(path: Path | None) -> Path | None:
    return path if path is not None and path.exists() else None


def _verdict(quality: dict | None) -> tuple[str, str]:
    if quality is None:
        return "unknown", "the method gives no verdict of its own"
    if quality["likely_failed"]:
        return "likely failed", quality.get("reason") or ""
    return "looks ok", ""


def _link(path: Path | None, base: Path, text: str) -> str:
    if path is None:
        return ""
    rel = Path(os.path.relpath(path, base)).as_posix()
    return f'<a href="{html.escape(rel)}">{html.escape(text)}</a>'


def _fmt(value: Any, spec: str, empty: str = "&ndash;") -> str:
    if value is None or (isinstance(value, float) and not np.isfinite(value)):
        return empty
    return format(value, spec)


def sequence_part(inputs: SequenceInputs, label: str, link_base: Path, config: ReportConfig | None = None) -> dict:
    """The sequence's table ``row`` (plain values) and ``html`` section, as one JSON-able dict.

    Raises:
        InputError: no poses, or every pose interpolated (naming the poses manifest).
    """
    config = config or ReportConfig()
    frames = read_manifest(inputs.frames, "frames")
    poses = read_manifest(inputs.poses, "poses")
    if poses.num_rows == 0:
        raise InputError(inputs.poses, f"no {label} poses for {inputs.name}: nothing to report")
    order = np.argsort(np.asarray(poses.column("frame_index").to_numpy()), kind="stable")
    poses = poses.take(order)
    world_from_cam, _ = column_to_matrices(poses.column("world_from_cam"))
    index = np.asarray(poses.column("frame_index").to_numpy(), dtype=np.int64)
    kinds = (poses.column("pose_kind").to_pylist() if "pose_kind" in poses.column_names else [None] * poses.num_rows)
    counts = {k: sum(1 for v in kinds if v == k) for k in ("registered", "interpolated", "bridged")}
    if counts["interpolated"] == poses.num_rows:
        # Not an error of the report: the estimate has no measured pose. Say so, naming the manifest, and
        # show the sequence as failed with its thumbnails.
        problem = str(InputError(inputs.poses, f"every one of the {poses.num_rows} {label} poses of {inputs.name} "
                                 "is interpolated: no frame was registered, so there is no trajectory to show"))
        logger.warning("report: %s", problem)
        return _unregistered(inputs, label, config, frames, poses.num_rows, problem)
    quality = read_manifest(inputs.quality, "quality").to_pylist()[0] if _opt(inputs.quality) else None
    evaluation = read_manifest(inputs.evaluation, "evaluations").to_pylist()[0] if _opt(inputs.evaluation) else None
    if evaluation is not None and evaluation.get("ate_se3_cm") is None:
        evaluation = None  # not evaluated (no ground truth, or an error): no error numbers to show
    pairs = read_manifest(inputs.pairs, "pairs") if _opt(inputs.pairs) else None
    signals = frame_signals(index, world_from_cam, pairs)
    runtime = quality.get("runtime_s") if quality else None
    if runtime is None:
        value = read_metadata(inputs.poses).get("runtime_s")
        runtime = float(value) if value is not None else None
    verdict, reason = _verdict(quality)
    row = {
        "sequence": inputs.name, "frames": int(frames.num_rows), "posed": int(poses.num_rows),
        "registered": counts["registered"], "interpolated": counts["interpolated"], "bridged": counts["bridged"],
        "kinds_known": any(k is not None for k in kinds),
        "loops": quality["loops_accepted"] if quality else None,
        "depth_agreement": quality.get("depth_agreement") if quality else None,
        "refinement": quality.get("refinement") if quality else None,
        "runtime_s": runtime, "verdict": verdict, "reason": reason,
        "median_residual_m": signals.median_residual_m,
        "ate_se3_cm": evaluation["ate_se3_cm"] if evaluation else None,
        "rot_err_mean_deg": evaluation.get("rot_err_mean_deg") if evaluation else None,
        "success": bool(evaluation["success"]) if evaluation else None,
        "trivial": bool(evaluation.get("trivial")) if evaluation else None,
    }
    return {"row": row, "html": _section(inputs, label, link_base, config, row, frames, world_from_cam, kinds, signals,
                                         evaluation)}


def _unregistered(inputs: SequenceInputs, label: str, config: ReportConfig, frames, posed: int, problem: str) -> dict:  # noqa: ANN001
    row = {"sequence": inputs.name, "frames": int(frames.num_rows), "posed": posed, "registered": 0,
           "interpolated": posed, "bridged": 0, "kinds_known": True, "loops": None, "depth_agreement": None,
           "refinement": None, "runtime_s": None, "verdict": "likely failed",
           "reason": "every pose is interpolated (no frame registered)", "median_residual_m": None,
           "ate_se3_cm": None, "rot_err_mean_deg": None, "success": None, "trivial": None}
    name = html.escape(inputs.name)
    text = "\n".join([f'<section class="sequence failed" id="seq-{name}">', f"<h2>{name}</h2>",
                      f'<p class="facts"><span class="badge bad">likely failed</span> '
                      f'<span class="reason">{html.escape(problem)}</span></p>', _thumbnails(frames, config),
                      "</section>"])
    return {"row": row, "html": text}


def _section(inputs: SequenceInputs, label: str, base: Path, config: ReportConfig, row: dict, frames, world_from_cam,
             kinds, signals, evaluation) -> str:  # noqa: ANN001 - internal
    name = html.escape(inputs.name)
    badge = {"likely failed": "bad", "looks ok": "good"}.get(row["verdict"], "neutral")
    facts = [f'<span class="badge {badge}">{html.escape(row["verdict"])}</span>']
    if row["reason"]:
        facts.append(f'<span class="reason">{html.escape(row["reason"])}</span>')
    facts.append(f"{row['registered']} registered, {row['interpolated']} interpolated, {row['bridged']} bridged"
                 f" of {row['frames']} frames" if row["kinds_known"] else f"{row['posed']} of {row['frames']} frames posed")
    if evaluation is not None:
        result = "success" if evaluation["success"] else "fail"
        facts.append(f"ATE {evaluation['ate_se3_cm']:.2f} cm, rotation {_fmt(evaluation.get('rot_err_mean_deg'), '.2f')}"
                     f" deg ({result})")
    links = [x for x in (_link(_opt(inputs.evaluation_plot), base, "evaluation picture"),
                         _link(_opt(inputs.mesh), base, "mesh (PLY)"),
                         _link(_opt(inputs.recording), base, "Rerun recording")) if x]
    parts = [f'<section class="sequence" id="seq-{name}">', f"<h2>{name}</h2>",
             f'<p class="facts">{" &middot; ".join(facts)}</p>']
    if links:
        parts.append(f'<p class="links">{" &middot; ".join(links)}</p>')
    parts.append('<div class="figures">')
    parts.append(_figure(data_uri(trajectory_figure(world_from_cam, kinds), "image/png"),
                         "Trajectory (estimate, no ground truth used), coloured by pose kind"))
    parts.append(_figure(data_uri(signals_figure(signals, kinds), "image/png"),
                         "Ground-truth-free signals: accepted pairs per frame and their residual to the final poses"))
    if evaluation is not None and _opt(inputs.evaluation_plot):
        parts.append(_figure(data_uri(picture(inputs.evaluation_plot, config.picture_width), "image/png"),
                             "Against the ground truth: aligned trajectories and error over time"))
    if _opt(inputs.mesh_preview):
        preview = shrink(read_image(inputs.mesh_preview), config.picture_width)
        parts.append(_figure(data_uri(jpeg(preview, 85), "image/jpeg"), "Fused mesh (TSDF), orthographic preview",
                             "square"))
    parts.append("</div>")
    parts.append(_thumbnails(frames, config))
    parts.append("</section>")
    return "\n".join(parts)


def _figure(uri: str, caption: str, cls: str = "") -> str:
    klass = f' class="{cls}"' if cls else ""
    return f'<figure{klass}><img src="{uri}" alt="{html.escape(caption)}"><figcaption>{html.escape(caption)}</figcaption></figure>'


def _thumbnails(frames, config: ReportConfig) -> str:  # noqa: ANN001 - a FRAMES table
    rows = thumbnail_indices(frames.num_rows, config.thumbnails)
    paths = frames.column("rgb_path").to_pylist()
    index = frames.column("index").to_pylist()
    cells = []
    for r in rows:
        try:
            image = shrink(read_image(paths[r]), config.thumbnail_width)
        except InputError as exc:  # one unreadable image must not hide the rest of the report
            logger.warning("report: %s", exc)
            cells.append(f'<div class="thumb missing">frame {index[r]}: unreadable</div>')
            continue
        cells.append(f'<figure class="thumb"><img src="{data_uri(jpeg(image, 75), "image/jpeg")}" '
                     f'alt="frame {index[r]}"><figcaption>frame {index[r]}</figcaption></figure>')
    return f'<div class="strip">{"".join(cells)}</div>'
