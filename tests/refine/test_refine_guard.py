"""The refine stage keeps a bundle adjustment only as a small correction: a result that throws a frame far
from its synchronized pose (a weakly constrained frame in the robust loss's flat tail; seen on the demo,
where it turned a 0.4 cm trajectory into a 43 cm one while the held-aside median barely moved) is refused,
while a scale correction of a few percent, or drift spread over many steps, is not."""

from __future__ import annotations

import numpy as np

from stages.refine.refine import RefineConfig, largest_step_change


def _line(n: int, step: float) -> np.ndarray:
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = step * np.arange(n)
    return poses


def test_small_corrections_pass_and_a_thrown_frame_is_refused() -> None:
    config = RefineConfig()
    before = _line(30, 0.02)
    registered = np.ones(30, bool)
    assert largest_step_change(before, _line(30, 0.021), registered, config) is None  # 5% scale correction
    drift = before.copy()
    drift[:, 1, 3] += np.linspace(0.0, 0.3, 30)  # 30 cm of drift removed over the sequence
    assert largest_step_change(before, drift, registered, config) is None
    thrown = before.copy()
    thrown[5, :3, 3] += np.array([1.5, -0.8, 0.4])
    reason = largest_step_change(before, thrown, registered, config)
    assert reason is not None and "frame 4 to 5" in reason
    turned = before.copy()
    angle = np.radians(12.0)
    turned[20, :3, :3] = [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
    assert "deg" in (largest_step_change(before, turned, registered, config) or "")


def test_unregistered_frames_are_not_judged() -> None:
    config = RefineConfig()
    before = _line(10, 0.02)
    after = before.copy()
    after[4, :3, 3] += 2.0  # an interpolated frame: not part of the refinement's result
    registered = np.ones(10, bool)
    registered[4] = False
    assert largest_step_change(before, after, registered, config) is None
