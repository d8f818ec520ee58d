"""The loss curve and the held-aside registration metric: Parquet tables and one PNG."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from manifests import atomic_open

HISTORY_SCHEMA = pa.schema([
    pa.field("step", pa.int32(), nullable=False),  # 1-based optimizer step
    pa.field("loss", pa.float64()),  # mean over the batch's clips; null when the step was skipped
    pa.field("lr", pa.float64(), nullable=False),
    pa.field("grad_norm", pa.float64()),  # before clipping
    pa.field("skipped", pa.bool_(), nullable=False),  # non-finite loss: no update
    pa.field("seconds", pa.float64(), nullable=False),  # wall time of the step (data loading included)
])

EVAL_SCHEMA = pa.schema([
    pa.field("step", pa.int32(), nullable=False),  # optimizer steps taken before the evaluation (0 = start)
    pa.field("clips", pa.int32(), nullable=False),
    pa.field("loss", pa.float64()),  # the training loss on the held-aside clips
    pa.field("views_with_gt", pa.int32(), nullable=False),  # non-reference views scored against ground truth
    pa.field("rot_err_mean_deg", pa.float64()),  # synchronized poses vs ground truth, anchored at view 0
    pa.field("rot_err_median_deg", pa.float64()),
    pa.field("trans_err_mean_cm", pa.float64()),
    pa.field("trans_err_median_cm", pa.float64()),
    pa.field("success_rate", pa.float64()),  # share of views under 5 deg and 10 cm
])


def _write(rows: list[dict], schema: pa.Schema, path: Path) -> Path:
    table = pa.Table.from_pylist([{f.name: r.get(f.name) for f in schema} for r in rows], schema=schema)
    with atomic_open(path, "wb") as handle:
        pq.write_table(table, handle)
    return path


def write_history(rows: list[dict], path: Path) -> Path:
    return _write(rows, HISTORY_SCHEMA, path)


def write_evaluation(rows: list[dict], path: Path) -> Path:
    return _write(rows, EVAL_SCHEMA, path)


def _smooth(values: np.ndarray, width: int) -> np.ndarray:
    out = np.full(len(values), np.nan)
    for k in range(len(values)):
        window = values[max(0, k - width + 1): k + 1]
        window = window[np.isfinite(window)]
        if len(window):
            out[k] = window.mean()
    return out


def plot_curves(history: list[dict], evaluation: list[dict], path: Path, title: str) -> Path:
    """Training loss (and its running mean), held-aside loss, and the held-aside pose errors over steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    has_gt = any(e.get("rot_err_mean_deg") is not None for e in evaluation)
    fig, axes = plt.subplots(1, 2 if has_gt else 1, figsize=(11 if has_gt else 6, 4), squeeze=False)
    ax = axes[0, 0]
    steps = np.array([h["step"] for h in history])
    loss = np.array([np.nan if h["loss"] is None else h["loss"] for h in history], dtype=np.float64)
    if len(steps):
        ax.plot(steps, loss, color="0.75", lw=0.8, label="training loss")
        ax.plot(steps, _smooth(loss, max(1, len(steps) // 20)), color="C0", lw=1.5, label="running mean")
    evals = [e for e in evaluation if e.get("loss") is not None]
    if evals:
        ax.plot([e["step"] for e in evals], [e["loss"] for e in evals], "o-", color="C3", label="held-aside clips")
    ax.set_xlabel("step")
    ax.set_ylabel("registration loss (m)")
    ax.set_title(title)
    ax.legend()
    if has_gt:
        ax = axes[0, 1]
        scored = [e for e in evaluation if e.get("rot_err_mean_deg") is not None]
        s = [e["step"] for e in scored]
        ax.plot(s, [e["rot_err_median_deg"] for e in scored], "o-", color="C1", label="rotation, median (deg)")
        ax.plot(s, [e["trans_err_median_cm"] for e in scored], "s-", color="C2", label="translation, median (cm)")
        ax2 = ax.twinx()
        ax2.plot(s, [100 * e["success_rate"] for e in scored], "^--", color="C4", label="success (< 5 deg, < 10 cm)")
        ax2.set_ylabel("success (%)")
        ax2.set_ylim(0, 100)
        ax.set_xlabel("step")
        ax.set_title("held-aside clips: synchronized poses vs ground truth")
        lines = ax.get_legend_handles_labels()
        lines2 = ax2.get_legend_handles_labels()
        ax.legend(lines[0] + lines2[0], lines[1] + lines2[1], fontsize=8)
    fig.tight_layout()
    with atomic_open(path, "wb") as handle:
        fig.savefig(handle, format="png", dpi=100)
    plt.close(fig)
    return path
