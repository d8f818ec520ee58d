"""Umeyama alignment recovers known rigid and similarity transforms."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stages.evaluate import umeyama_alignment


def test_recovers_a_similarity_exactly() -> None:
    rng = np.random.default_rng(0)
    source = rng.normal(size=(50, 3))
    R = Rotation.random(random_state=1).as_matrix()
    t = np.array([0.3, -2.0, 5.0])
    target = 2.5 * source @ R.T + t
    sim = umeyama_alignment(source, target, with_scale=True)
    np.testing.assert_allclose(sim.rotation, R, atol=1e-12)
    np.testing.assert_allclose(sim.translation, t, atol=1e-12)
    assert sim.scale == pytest.approx(2.5, abs=1e-12)
    np.testing.assert_allclose(sim.apply(source), target, atol=1e-12)


def test_rigid_alignment_keeps_scale_one_and_a_proper_rotation() -> None:
    rng = np.random.default_rng(1)
    source = rng.normal(size=(20, 3))
    mirrored = source * np.array([1.0, 1.0, -1.0])  # best orthogonal fit would be a reflection
    sim = umeyama_alignment(source, mirrored, with_scale=False)
    assert sim.scale == 1.0
    assert np.linalg.det(sim.rotation) == pytest.approx(1.0)
    np.testing.assert_allclose(sim.rotation.T @ sim.rotation, np.eye(3), atol=1e-12)


def test_bad_inputs() -> None:
    with pytest.raises(ValueError, match="N x 3"):
        umeyama_alignment(np.zeros((3, 3)), np.zeros((4, 3)), with_scale=False)
    with pytest.raises(ValueError, match="coincide"):
        umeyama_alignment(np.ones((5, 3)), np.random.default_rng(0).normal(size=(5, 3)), with_scale=True)
