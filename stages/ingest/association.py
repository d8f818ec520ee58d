"""One-to-one association of rgb and depth images by nearest timestamp (TUM RGB-D)."""

from __future__ import annotations

import numpy as np


def associate_timestamps(rgb_ts: np.ndarray, depth_ts: np.ndarray, max_dt: float) -> list[tuple[int, int]]:
    """Pair rgb and depth frames whose timestamps differ by less than ``max_dt`` seconds.

    Candidate pairs are accepted greedily from the smallest |dt| up, each frame used at most once (as
    TUM's ``associate.py`` does); pairs that would cross an earlier accepted pair in time are dropped,
    so both index sequences increase.

    Args:
        rgb_ts: [N] sorted rgb timestamps (s).
        depth_ts: [M] sorted depth timestamps (s).
        max_dt: strict bound on |t_rgb - t_depth|.

    Returns:
        (rgb index, depth index) pairs sorted by rgb index.
    """
    rgb_ts = np.asarray(rgb_ts, dtype=np.float64)
    depth_ts = np.asarray(depth_ts, dtype=np.float64)
    candidates: list[tuple[float, int, int]] = []
    lo = np.searchsorted(depth_ts, rgb_ts - max_dt, side="left")
    hi = np.searchsorted(depth_ts, rgb_ts + max_dt, side="right")
    for i, (a, b) in enumerate(zip(lo, hi)):
        for j in range(a, b):
            dt = abs(rgb_ts[i] - depth_ts[j])
            if dt < max_dt:
                candidates.append((dt, i, j))
    candidates.sort()
    used_rgb: set[int] = set()
    used_depth: set[int] = set()
    pairs = []
    for _, i, j in candidates:
        if i in used_rgb or j in used_depth:
            continue
        used_rgb.add(i)
        used_depth.add(j)
        pairs.append((i, j))
    pairs.sort()
    ordered: list[tuple[int, int]] = []
    for i, j in pairs:
        if not ordered or j > ordered[-1][1]:
            ordered.append((i, j))
    return ordered
