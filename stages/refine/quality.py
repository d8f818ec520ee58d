"""The estimator's own verdict on a sequence, without ground truth: is the trajectory likely wrong?"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass
class QualityConfig:
    """A sequence is flagged ``likely_failed`` when any of these limits is crossed."""

    min_share_with_pairs: float = 0.9  # frames with >= k accepted pairs
    max_interpolated_share: float = 0.05
    max_components: int = 1
    max_median_residual_m: float = 0.03
    max_median_residual_deg: float = 2.0
    min_depth_agreement: float = 0.6  # dense depth consistency of frames apart (stages.refine.consistency)
    agreement_gap: int = 10  # frames apart for that check
    # frame boundaries where the synchronized poses contradict every short pair across (stages.sync.sync)
    max_short_pair_breaks: int = 0

    def judge(self, stats: dict[str, Any]) -> dict[str, Any]:
        """-> {"likely_failed": bool, "reason": str | None} from the sync stage's statistics."""
        reasons = []
        n = max(int(stats.get("num_frames") or 0), 1)
        if n == 1:  # one frame: its pose is the world frame, nothing can be wrong
            return {"likely_failed": False, "reason": None}
        share = stats.get("share_with_min_pairs")
        if share is not None and share < self.min_share_with_pairs:
            reasons.append(f"only {share:.0%} of frames have >= {stats.get('min_pairs')} accepted pairs")
        interpolated = int(stats.get("frames_interpolated") or 0)
        if interpolated / n > self.max_interpolated_share:
            reasons.append(f"{interpolated} of {n} frames unregistered (interpolated)")
        components = int(stats.get("components") or 0)
        if components > self.max_components:
            reasons.append(f"{components} disconnected components (bridged)")
        res_m, res_deg = stats.get("median_residual_m"), stats.get("median_residual_deg")
        if res_m is None:
            reasons.append("no synchronized pairs")
        elif res_m > self.max_median_residual_m or (res_deg or 0.0) > self.max_median_residual_deg:
            reasons.append(f"median pair residual {res_m * 100:.1f} cm / {res_deg:.1f} deg after sync")
        breaks = stats.get("short_pair_breaks")
        if breaks is not None and breaks > self.max_short_pair_breaks:
            first = stats.get("first_short_pair_break")
            where = "" if first is None else f" (first: frames {first} | {first + 1})"
            reasons.append(f"the poses contradict every short pair across {breaks} frame boundaries{where}")
        agreement = stats.get("depth_agreement")
        if agreement is not None and agreement < self.min_depth_agreement:
            reasons.append(f"depth maps agree on only {agreement:.0%} of pixels {self.agreement_gap} frames apart")
        return {"likely_failed": bool(reasons), "reason": "; ".join(reasons) or None}
