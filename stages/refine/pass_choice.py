"""Keep a later pass's poses only when they are measurably better than the pass before, without ground truth.

Fine-tuned features (pass k) do not always give a better trajectory than the features they were tuned
from (pass k - 1). The two trajectories of a sequence are compared on the dense depth residual of
:func:`stages.refine.consistency.pair_residuals` (the same frame pairs for both; depth maps only, so it
favours neither set of features); pass k's own poses are kept only when they lower it by at least
``min_gain`` (relative) *and* the drop is consistent over the frame pairs (a paired t statistic of the
per-pair differences at or below ``-min_t``: a few pairs that one trajectory happens to fit much better
do not decide it); otherwise the earlier poses are carried forward and the quality manifest says so.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .consistency import pair_residuals


@dataclass
class PassChoiceConfig:
    """enabled: compare with the previous pass at all; min_gain: relative drop of the depth residual a
    later pass needs for its own poses to be kept; min_t: how consistent that drop must be over the frame
    pairs (paired t statistic). Ties go to the earlier pass: it is what the later one was built from."""

    enabled: bool = True
    min_gain: float = 0.02
    min_t: float = 2.0
    gaps: tuple[int, ...] = (5, 10, 20)
    pairs_per_gap: int = 40

    def __post_init__(self) -> None:
        self.gaps = tuple(int(g) for g in self.gaps)
        if not 0.0 <= self.min_gain < 1.0:
            raise ValueError(f"pass_choice.min_gain must be in [0, 1), got {self.min_gain}")


@dataclass
class PassChoice:
    keep_new: bool
    residual_new: float | None
    residual_previous: float | None
    t_statistic: float | None = None  # of the per-pair differences new - previous (negative: new better)

    @property
    def residual_kept(self) -> float | None:
        return self.residual_new if self.keep_new else self.residual_previous


def choose_pass(frames: list[dict[str, Any]], new_world_from_cam: np.ndarray, previous_world_from_cam: np.ndarray,
                config: PassChoiceConfig) -> PassChoice:
    """Compare a pass's trajectory [N x 4 x 4] with the previous pass's [N x 4 x 4] on the same frames."""
    new, previous = pair_residuals(frames, [new_world_from_cam, previous_world_from_cam], config.gaps,
                                   config.pairs_per_gap)
    if new.size == 0:  # nothing overlaps: no evidence against the new pass
        return PassChoice(True, None, None)
    diff = new - previous
    spread = diff.std(ddof=1) / np.sqrt(diff.size) if diff.size > 1 else 0.0
    t = float(diff.mean() / spread) if spread > 0 else (0.0 if diff.mean() == 0 else float(np.sign(diff.mean())) * np.inf)
    better = new.mean() <= (1.0 - config.min_gain) * previous.mean() and t <= -config.min_t
    return PassChoice(bool(better), float(new.mean()), float(previous.mean()), t)
