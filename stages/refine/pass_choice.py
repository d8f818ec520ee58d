"""Keep a later pass's poses only when they are measurably better than the pass before, without ground truth.

Fine-tuned features (pass k) do not always give a better trajectory than the features they were tuned
from (pass k - 1). The two trajectories of a sequence are compared on the same frame pairs, 5, 10 and 20
frames apart, by a witness that uses none of the features:

- ``signal="odometry"`` (default): :func:`stages.refine.consistency.odometry_disagreement`, how far each
  trajectory's relative pose moves the points of a frame away from where dense RGB-D odometry between the
  two frames puts them (squared, so the odometry's own error cancels in the difference); the score is
  its root mean square in metres.
- ``signal="depth"``: the dense depth residual of :func:`stages.refine.consistency.pair_residuals` (the
  mean relative depth disagreement of the warped depth maps). It moved by less than 2% between passes whose
  ATE differed by half (docs/finetune-keypoints.md): sensor noise of a few millimetres per pixel hides
  millimetre differences of the poses that an alignment of all the pixels resolves.

Pass k's own poses are kept only when they lower the score by at least ``min_gain`` (relative) *and* the
drop is consistent over the frame pairs (a paired t statistic of the per-pair differences at or below
``-min_t``: a few pairs that one trajectory happens to fit much better do not decide it); otherwise the
earlier poses are carried forward and the quality manifest says so.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .consistency import odometry_disagreement, pair_residuals

SIGNALS = ("odometry", "depth")
MIN_ODOMETRY_PAIRS = 8  # fewer frame pairs on which the odometry agrees with itself: the depth signal decides


@dataclass
class PassChoiceConfig:
    """enabled: compare with the previous pass at all; signal: ``odometry`` or ``depth`` (module docstring);
    min_gain: relative drop of the score a later pass needs for its own poses to be kept; min_t: how
    consistent that drop must be over the frame pairs (paired t statistic); max_split_m: the odometry
    signal uses a pair only where the alignments started from either trajectory agree this closely. Ties go
    to the earlier pass: it is what the later one was built from."""

    enabled: bool = True
    signal: str = "odometry"
    min_gain: float = 0.02
    min_t: float = 2.0
    gaps: tuple[int, ...] = (5, 10, 20)
    pairs_per_gap: int = 40
    max_split_m: float = 0.002

    def __post_init__(self) -> None:
        self.gaps = tuple(int(g) for g in self.gaps)
        if not 0.0 <= self.min_gain < 1.0:
            raise ValueError(f"pass_choice.min_gain must be in [0, 1), got {self.min_gain}")
        if self.signal not in SIGNALS:
            raise ValueError(f"pass_choice.signal must be one of {SIGNALS}, got {self.signal!r}")


@dataclass
class PassChoice:
    """residual_*: each trajectory's score (the signal's, lower is better); pairs: the frame pairs scored."""

    keep_new: bool
    residual_new: float | None
    residual_previous: float | None
    t_statistic: float | None = None  # of the per-pair differences new - previous (negative: new better)
    signal: str = "depth"
    pairs: int = 0

    @property
    def residual_kept(self) -> float | None:
        return self.residual_new if self.keep_new else self.residual_previous


def choose_pass(frames: list[dict[str, Any]], new_world_from_cam: np.ndarray, previous_world_from_cam: np.ndarray,
                config: PassChoiceConfig, odometry: Any = None) -> PassChoice:
    """Compare a pass's trajectory [N x 4 x 4] with the previous pass's [N x 4 x 4] on the same frames.
    odometry: the run's OdometryConfig for the odometry signal (its gaps are not used; default settings when
    None)."""
    trajectories = [new_world_from_cam, previous_world_from_cam]
    signal = config.signal
    if signal == "odometry":
        new, previous = odometry_disagreement(frames, trajectories, config.gaps, config.pairs_per_gap,
                                              config.max_split_m, odometry=odometry)
        if new.size < MIN_ODOMETRY_PAIRS:  # the alignments rarely agree (texture-poor, or one pass far off)
            signal = "depth"
    if signal == "depth":
        new, previous = pair_residuals(frames, trajectories, config.gaps, config.pairs_per_gap)
    score = (lambda v: float(np.sqrt(v.mean()))) if signal == "odometry" else (lambda v: float(v.mean()))
    if new.size == 0:  # nothing overlaps: no evidence against the new pass
        return PassChoice(True, None, None, signal=signal)
    diff = new - previous
    spread = diff.std(ddof=1) / np.sqrt(diff.size) if diff.size > 1 else 0.0
    t = float(diff.mean() / spread) if spread > 0 else (0.0 if diff.mean() == 0 else float(np.sign(diff.mean())) * np.inf)
    better = score(new) <= (1.0 - config.min_gain) * score(previous) and t <= -config.min_t
    return PassChoice(bool(better), score(new), score(previous), t, signal, int(new.size))
