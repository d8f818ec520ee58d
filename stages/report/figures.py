"""The pictures of a report section, as small PNG/JPEG bytes (inlined as data URIs by the page).

The trajectory views use the evaluation plots' principal axes and pose-kind colours
(:mod:`stages.evaluate.plots`), so a report and an evaluation picture of one sequence look alike; these
need no ground truth. matplotlib is imported lazily with the headless Agg backend.
"""

from __future__ import annotations

import base64
import io
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from stages.common import InputError
from stages.evaluate.plots import KIND_STYLE, principal_axes

from .signals import FrameSignals

REGISTERED_COLOUR = "tab:blue"
DPI = 100


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _png(fig) -> bytes:  # noqa: ANN001 - a matplotlib figure
    plt = _pyplot()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=DPI)
    plt.close(fig)
    return buffer.getvalue()


def data_uri(data: bytes, mime: str) -> str:
    return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"


def trajectory_figure(world_from_cam: np.ndarray, kinds: Sequence[str | None]) -> bytes:
    """PNG: camera positions of [N x 4 x 4] from above and from the side (their own principal axes),
    the path in blue with interpolated / bridged frames marked as in the evaluation pictures."""
    plt = _pyplot()
    positions = world_from_cam[:, :3, 3]
    axes3 = principal_axes(positions)
    p = (positions - positions.mean(axis=0)) @ axes3.T
    kinds = np.asarray(list(kinds), dtype=object)
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.6))
    for panel, (i, j, name) in zip(ax, ((0, 1, "from above"), (0, 2, "from the side"))):
        panel.plot(p[:, i], p[:, j], "-", color=REGISTERED_COLOUR, lw=1.2, label="estimate")
        panel.plot(p[0, i], p[0, j], "o", color="black", ms=5, label="first frame")
        for kind, (colour, marker) in KIND_STYLE.items():
            sel = kinds == kind
            if sel.any():
                panel.plot(p[sel, i], p[sel, j], marker, color=colour, ms=5, ls="none", label=f"{kind} ({int(sel.sum())})")
        panel.set_title(f"trajectory {name}", fontsize=10)
        panel.set_xlabel(f"principal axis {i + 1} (m)", fontsize=8)
        panel.set_ylabel(f"principal axis {j + 1} (m)", fontsize=8)
        panel.tick_params(labelsize=7)
        panel.set_aspect("equal", adjustable="datalim")
        panel.grid(alpha=0.3)
    ax[0].legend(fontsize=7, loc="best")
    fig.tight_layout()
    return _png(fig)


def signals_figure(signals: FrameSignals, kinds: Sequence[str | None]) -> bytes:
    """PNG: per-frame accepted pair count and pair residual to the final poses, over the frame index."""
    plt = _pyplot()
    f = signals.frame_index
    kinds = np.asarray(list(kinds), dtype=object)
    fig, ax = plt.subplots(1, 2, figsize=(9, 2.8))
    ax[0].step(f, signals.pair_count, where="mid", color=REGISTERED_COLOUR, lw=1.0)
    ax[0].set_ylabel("accepted pairs", fontsize=8)
    ax[0].set_ylim(bottom=0)
    ax[1].plot(f, signals.residual_m * 100.0, "-", color=REGISTERED_COLOUR, lw=1.0)
    ax[1].set_ylabel("pair residual (cm)", fontsize=8)
    ax[1].set_ylim(bottom=0)
    for panel, values in ((ax[0], signals.pair_count.astype(float)), (ax[1], signals.residual_m * 100.0)):
        for kind, (colour, marker) in KIND_STYLE.items():
            sel = kinds == kind
            if sel.any():
                panel.plot(f[sel], np.nan_to_num(values[sel]), marker, color=colour, ms=4, ls="none", label=kind)
        panel.set_xlabel("frame", fontsize=8)
        panel.tick_params(labelsize=7)
        panel.grid(alpha=0.3)
        if any(k in kinds for k in KIND_STYLE):
            panel.legend(fontsize=7, loc="best")
    ax[0].set_title("pairs per frame", fontsize=10)
    ax[1].set_title("median pair residual to the final poses", fontsize=10)
    fig.tight_layout()
    return _png(fig)


def read_image(path: str | Path) -> np.ndarray:
    """BGR uint8 image; InputError naming the file when it is missing or unreadable."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        problem = "does not exist" if not Path(path).exists() else "cannot be decoded (corrupt or not an image)"
        raise InputError(path, f"image {problem}")
    return image


def shrink(image: np.ndarray, max_width: int) -> np.ndarray:
    """[H x W x 3] scaled down (never up) to at most ``max_width`` pixels wide."""
    h, w = image.shape[:2]
    if w <= max_width:
        return image
    return cv2.resize(image, (max_width, max(1, round(h * max_width / w))), interpolation=cv2.INTER_AREA)


def jpeg(image: np.ndarray, quality: int = 80) -> bytes:
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("could not encode a JPEG")
    return data.tobytes()


def png(image: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    if not ok:
        raise ValueError("could not encode a PNG")
    return data.tobytes()


def picture(path: str | Path, max_width: int) -> bytes:
    """A PNG file (an evaluation or mesh picture) scaled down to ``max_width``, as PNG bytes."""
    return png(shrink(read_image(path), max_width))


def thumbnail_indices(num_frames: int, count: int) -> list[int]:
    """Rows of about ``count`` frames spread evenly over ``num_frames`` (every k-th, the last included)."""
    if num_frames <= 0:
        return []
    step = max(1, int(np.ceil(num_frames / max(1, count))))
    rows = list(range(0, num_frames, step))
    if rows[-1] != num_frames - 1 and len(rows) < count + 1:
        rows.append(num_frames - 1)
    return rows
