"""The depth maps as a witness for long pairs, before they enter the pose graph.

A pair far apart in time (a loop closure, a retrieval pair) is registered from a few dozen keypoints. Where
the scene repeats itself (the same texture on shelves at different heights, identical chairs), those
keypoints can agree on the wrong place, and many such pairs between the same two stretches of the video
agree with each other: cycles through them close, and the robust synchronization cannot tell them from
right ones. Their depth maps can. Under the pair's transform, frame j's depth pixels moved into camera i
must land on the depth camera i measured there; for a wrong place a large share does not.

On the scaling benchmark's two-lap long_loop (1,000 frames at 160x120), 217 of 1,786 accepted long pairs
were off by 10-57 cm (one stretch of the second lap matched to the wrong height of the first): with a
tolerance of 6% + 2 cm their agreement was 0.61-0.88 (10th-90th percentile), that of the right ones
0.99-1.0. On the TUM sample, right long pairs agree 0.89-0.99 (noisy depth).

A pair whose depth maps agree is *verified*: the robust synchronization trusts it from the first solve
(``syncmatch.robust_synchronize(verified=...)``) and the sync stage's long-pair gate does not apply to it.
A pair whose depth maps disagree is rejected (its reason says by how much). A pair whose depth maps barely
overlap in view says nothing and is left to the other checks.
"""

from __future__ import annotations

import dataclasses
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import numpy as np

from stages.common.registration import PairRegistration
from stages.common.rgbd import Camera, load_depth
from stages.refine.consistency import depths_seen, lifted_depth_grid, share_within


DEPTH_REJECTION = "depth maps disagree"  # how a rejected pair's reason starts


@dataclass(frozen=True)
class _Frame:
    depth: np.ndarray  # [H x W] metres (0 = invalid)
    points: np.ndarray  # [P x 3] a regular grid of its valid depth pixels, lifted into its camera
    camera: Camera


class DepthWitness:
    """Depth agreement of frame pairs under given transforms, over the frames manifest's depth maps.

    The test of :func:`stages.refine.consistency.warped_depths`: frame j's depth pixels on a regular grid
    of about ``samples`` are lifted, moved into camera i and projected to the nearest pixel; of those that
    land where i measured a depth (at least ``min_visible`` of them, else no verdict), the share within
    ``tolerance`` * depth + ``floor_m`` of i's depth agrees.

    Frames are read on demand and the most recently used kept, up to ``cache_mib`` (loop closures jump
    across the sequence: 1,000 frames at 160x120 take 77 MiB, a 640x480 frame 1.2 MiB); an agreement is
    remembered per pair and transform (the sync stage asks again after every solve)."""

    def __init__(self, frames: list[dict[str, Any]], *, tolerance: float = 0.06, floor_m: float = 0.02,
                 samples: int = 1500, min_visible: float = 0.2, cache_mib: float = 384.0) -> None:
        self.frames = frames
        self.tolerance = tolerance
        self.floor_m = floor_m
        self.samples = samples
        self.min_visible = min_visible
        self.cache_bytes = int(cache_mib * 2**20)
        self._cached_bytes = 0
        self._cache: OrderedDict[int, _Frame] = OrderedDict()
        self._known: dict[tuple[int, int, bytes], float | None] = {}

    def _frame(self, k: int) -> _Frame:
        frame = self._cache.pop(k, None)
        if frame is None:
            depth = load_depth(self.frames[k])
            camera = Camera.from_row(self.frames[k])
            frame = _Frame(depth, lifted_depth_grid(depth, camera, self.samples), camera)
            self._cached_bytes += depth.nbytes + frame.points.nbytes
        self._cache[k] = frame
        while self._cached_bytes > self.cache_bytes and len(self._cache) > 2:
            _, old = self._cache.popitem(last=False)
            self._cached_bytes -= old.depth.nbytes + old.points.nbytes
        return frame

    def _share(self, a: int, b: int, cam_a_from_cam_b: np.ndarray) -> float | None:
        target, source = self._frame(a), self._frame(b)
        if len(source.points) < 50:
            return None
        seen = depths_seen(source.points @ cam_a_from_cam_b[:3, :3].T + cam_a_from_cam_b[:3, 3], target.depth,
                           target.camera, self.min_visible)
        return None if seen is None else share_within(*seen, self.tolerance, self.floor_m)

    def agreement(self, i: int, j: int, cam_i_from_cam_j: np.ndarray) -> float | None:
        """Share of depth pixels that agree, the smaller of j moved into i and i moved into j; None when
        neither direction sees enough of the other frame's depth.

        cam_i_from_cam_j: [4 x 4]"""
        key = (i, j, np.ascontiguousarray(cam_i_from_cam_j, dtype=np.float64).tobytes())
        if key not in self._known:
            shares = [s for s in (self._share(i, j, cam_i_from_cam_j),
                                  self._share(j, i, np.linalg.inv(cam_i_from_cam_j))) if s is not None]
            self._known[key] = min(shares) if shares else None
        return self._known[key]


def agreement_threshold(regs: list[PairRegistration], witness: DepthWitness, max_span: int, ceiling: float,
                        margin: float, max_pairs: int = 60) -> tuple[float, float | None]:
    """The agreement a long pair of this sequence needs: ``ceiling``, or ``margin`` below what its accepted short
    pairs (at most ``max_span`` apart: checked by their short cycles) reach, whichever is lower. A sensor whose
    depth is noisier than the tolerance allows lowers the bar with its own short pairs, so its right loop
    closures are not all rejected; on the suite and the TUM sample the short pairs' median is 0.96-1.0.

    -> (threshold, the short pairs' median agreement over up to ``max_pairs`` evenly spread ones, None when
    none overlaps)"""
    short = [r for r in regs if r.accepted and r.confidence > 0 and 0 < r.j - r.i <= max_span]
    if not short:
        return ceiling, None
    picks = np.unique(np.linspace(0, len(short) - 1, min(max_pairs, len(short))).astype(int))
    values = [witness.agreement(short[k].i, short[k].j, short[k].cam_i_from_cam_j) for k in picks]
    values = [v for v in values if v is not None]
    if not values:
        return ceiling, None
    reference = float(np.median(values))
    return min(ceiling, reference - margin), reference


def witness_long_pairs(regs: list[PairRegistration], witness: DepthWitness, min_span: int, min_agreement: float
                       ) -> tuple[list[PairRegistration], np.ndarray]:
    """Check the accepted pairs more than ``min_span`` frames apart against their depth maps.

    -> (the registrations, those whose depth maps disagree (agreement < ``min_agreement``) now rejected,
    verified [R] bool: accepted pairs whose depth maps agree)"""
    out: list[PairRegistration] = []
    verified = np.zeros(len(regs), dtype=bool)
    for k, reg in enumerate(regs):
        if reg.accepted and reg.confidence > 0 and reg.j - reg.i > min_span:
            share = witness.agreement(reg.i, reg.j, reg.cam_i_from_cam_j)
            if share is not None and share < min_agreement:
                reg = dataclasses.replace(reg, accepted=False, reason=f"{DEPTH_REJECTION} under its transform "
                                          f"({share:.0%} of depth pixels agree, {min_agreement:.0%} needed)")
            elif share is not None:
                verified[k] = True
        out.append(reg)
    return out, verified
