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


def test_a_larger_change_the_dense_odometry_witnesses_is_a_correction() -> None:
    """real_fast_motion: the two steps the guard refused moved 7.7 and 9.4 cm, each towards the truth; the
    odometry between those frames saw the step where the refinement put it."""
    config = RefineConfig()
    before = _line(10, 0.02)
    after = before.copy()
    after[5:, 1, 3] += 0.08  # the step from frame 4 to 5 moved by 8 cm (limit 5 cm + half of 2 cm)
    registered = np.ones(10, bool)
    assert "frame 4 to 5" in (largest_step_change(before, after, registered, config) or "")
    corrected = np.linalg.inv(after[4]) @ after[5]
    near = corrected.copy()
    near[1, 3] -= 0.01  # the odometry 1 cm from the new step, 7 cm from the old one
    assert largest_step_change(before, after, registered, config, {(4, 5): [near, corrected]}) is None
    old = np.linalg.inv(before[4]) @ before[5]
    # one estimate that agrees with the old step, a witness of another pair, or the check off: refused
    assert largest_step_change(before, after, registered, config, {(4, 5): [near, old]}) is not None
    assert largest_step_change(before, after, registered, config, {(3, 5): [near]}) is not None
    off = RefineConfig(step_witness=False)
    assert largest_step_change(before, after, registered, off, {(4, 5): [near]}) is not None
    thrown = before.copy()
    thrown[5, :3, 3] += np.array([1.5, -0.8, 0.4])  # a thrown frame: the odometry puts it nowhere near
    assert largest_step_change(before, thrown, registered, config, {(4, 5): [old], (5, 6): [old]}) is not None


def test_odometry_steps_are_keyed_by_the_earlier_frame() -> None:
    from stages.refine.pose_factors import PoseFactors
    from stages.refine.refine import odometry_steps

    m = np.eye(4)
    m[0, 3] = 0.1  # cam_b_from_cam_a
    far = np.eye(4)
    far[0, 3] = 0.3  # an alignment refused as a factor for moving the synchronized step too far
    factors = PoseFactors([2, 7], [3, 6], np.stack([m, m]), np.tile(np.eye(6), (2, 1, 1)), far=[(2, 3, far)])
    steps = odometry_steps(factors)
    assert set(steps) == {(2, 3), (6, 7)}
    np.testing.assert_allclose(steps[(2, 3)][0][0, 3], -0.1)  # cam_a_from_cam_b of 2 -> 3
    np.testing.assert_allclose(steps[(2, 3)][1][0, 3], -0.3)  # the refused one is a witness too
    np.testing.assert_allclose(steps[(6, 7)][0][0, 3], 0.1)  # (7 -> 6 measured): cam_6_from_cam_7 as given
    assert odometry_steps(None) == {}
    assert len(factors.subset(np.array([True, False])).far) == 1
