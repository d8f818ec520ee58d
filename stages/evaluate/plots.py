"""One picture per evaluated sequence: the aligned estimate over the ground truth, and its errors in time.

Panels: the trajectories seen from above and from the side (the ground truth's principal axes: the
plane of largest spread is "above"), the position error (after the SE(3) alignment, cm) and the
rotation error (after the rotation alignment, deg) per frame. Frames the method interpolated or bridged
(``pose_kind`` of the poses manifest) and frames without an estimate (held or interpolated by the
evaluation) are marked. matplotlib is imported lazily, with the headless Agg backend.
"""

from __future__ import annotations

import io
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from manifests import atomic_write_bytes

from .evaluate import AlignedEstimate

KIND_STYLE = {"interpolated": ("tab:orange", "x"), "bridged": ("tab:purple", "^")}
MISSING_COLOUR = "tab:red"


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def principal_axes(points: np.ndarray) -> np.ndarray:
    """[3 x 3] rows = directions of decreasing spread of [N x 3] points (identity when degenerate)."""
    centred = points - points.mean(axis=0)
    if len(points) < 2 or not np.any(centred):
        return np.eye(3)
    _, _, vt = np.linalg.svd(centred, full_matrices=True)
    return vt


def _kinds_at(aligned: AlignedEstimate, pose_timestamps: Sequence[float] | None,
              pose_kinds: Sequence[str | None] | None, tolerance_s: float) -> np.ndarray:
    """[M] pose kind of the estimate at each ground-truth frame (None where unknown)."""
    out = np.full(len(aligned.timestamps), None, dtype=object)
    if pose_timestamps is None or pose_kinds is None or not len(pose_timestamps):
        return out
    ts = np.asarray(pose_timestamps, dtype=np.float64)
    kinds = np.asarray(list(pose_kinds), dtype=object)
    order = np.argsort(ts)
    ts, kinds = ts[order], kinds[order]
    hi = np.searchsorted(ts, aligned.timestamps).clip(0, len(ts) - 1)
    lo = (hi - 1).clip(0, len(ts) - 1)
    pick = np.where(np.abs(ts[hi] - aligned.timestamps) <= np.abs(ts[lo] - aligned.timestamps), hi, lo)
    close = np.abs(ts[pick] - aligned.timestamps) <= tolerance_s
    out[close] = kinds[pick[close]]
    return out


def plot_sequence(path: str | os.PathLike[str], aligned: AlignedEstimate, *, title: str,
                  pose_timestamps: Sequence[float] | None = None, pose_kinds: Sequence[str | None] | None = None,
                  tolerance_s: float = 1e-3, dpi: int = 100) -> Path:
    """Write the PNG of one evaluated sequence (atomically) and return its path."""
    plt = _pyplot()
    gt = aligned.gt_world_from_cam[:, :3, 3]
    est = aligned.est_positions
    axes3 = principal_axes(gt)
    centre = gt.mean(axis=0)
    g, e = (gt - centre) @ axes3.T, (est - centre) @ axes3.T
    t = aligned.timestamps - aligned.timestamps[0]
    kinds = _kinds_at(aligned, pose_timestamps, pose_kinds, tolerance_s)
    missing = ~aligned.estimated

    fig, ax = plt.subplots(2, 2, figsize=(11, 8))
    for panel, (i, j, name) in zip(ax[0], ((0, 1, "from above"), (0, 2, "from the side"))):
        panel.plot(g[:, i], g[:, j], "-", color="black", lw=1.5, label="ground truth")
        panel.plot(e[:, i], e[:, j], "-", color="tab:blue", lw=1.0, label="estimate (SE(3)-aligned)")
        panel.plot(g[0, i], g[0, j], "o", color="black", ms=5)
        for kind, (colour, marker) in KIND_STYLE.items():
            sel = kinds == kind
            if sel.any():
                panel.plot(e[sel, i], e[sel, j], marker, color=colour, ms=5, ls="none", label=kind)
        if missing.any():
            panel.plot(g[missing, i], g[missing, j], ".", color=MISSING_COLOUR, ms=4, ls="none", label="no estimate")
        panel.set_title(f"trajectory {name}")
        panel.set_xlabel(f"principal axis {i + 1} (m)")
        panel.set_ylabel(f"principal axis {j + 1} (m)")
        panel.set_aspect("equal", adjustable="datalim")
        panel.grid(alpha=0.3)
    ax[0][0].legend(fontsize=8, loc="best")
    series = ((aligned.position_errors * 100.0, "position error (cm)"),
              (np.degrees(aligned.rotation_errors), "rotation error (deg)"))
    for panel, (values, label) in zip(ax[1], series):
        panel.plot(t, values, "-", color="tab:blue", lw=1.0)
        for kind, (colour, marker) in KIND_STYLE.items():
            sel = kinds == kind
            if sel.any():
                panel.plot(t[sel], values[sel], marker, color=colour, ms=5, ls="none", label=kind)
        if missing.any():
            panel.plot(t[missing], values[missing], ".", color=MISSING_COLOUR, ms=4, ls="none", label="no estimate")
            for k in np.flatnonzero(missing):
                panel.axvspan(t[k] - 0.5 * _step(t), t[k] + 0.5 * _step(t), color=MISSING_COLOUR, alpha=0.08, lw=0)
        panel.set_xlabel("time (s)")
        panel.set_ylabel(label)
        panel.set_ylim(bottom=0)
        panel.grid(alpha=0.3)
        if missing.any() or any(k in kinds for k in KIND_STYLE):
            panel.legend(fontsize=8, loc="best")
    fig.suptitle(title)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi)
    plt.close(fig)
    return Path(atomic_write_bytes(Path(path), buffer.getvalue()))


def _step(t: np.ndarray) -> float:
    return float(np.median(np.diff(t))) if len(t) > 1 else 1.0
