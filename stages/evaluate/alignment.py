"""Umeyama alignment of point sets: the rigid (SE(3)) or similarity (Sim(3)) transform that best maps one
set of positions onto another in the least-squares sense."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEGENERATE_VARIANCE = 1e-18  # m^2: below this the source points are one point and scale is undefined


@dataclass(frozen=True)
class Similarity:
    """x -> scale * rotation @ x + translation. rotation: [3 x 3], translation: [3]."""

    rotation: np.ndarray
    translation: np.ndarray
    scale: float

    def apply(self, points: np.ndarray) -> np.ndarray:
        """points: [N x 3] -> [N x 3]."""
        return self.scale * np.asarray(points) @ self.rotation.T + self.translation


def umeyama_alignment(source: np.ndarray, target: np.ndarray, with_scale: bool) -> Similarity:
    """Minimise sum_i ||target_i - (s R source_i + t)||^2 over R in SO(3), t, and s > 0 if ``with_scale``
    (else s = 1) -- Umeyama, PAMI 1991, with the reflection fixed by a sign on the smallest singular value.

    Args:
        source: [N x 3] points to move (the estimate's positions).
        target: [N x 3] points to match (the ground truth's positions).

    Raises:
        ValueError: shapes differ or N = 0; ``with_scale`` and all source points coincide.
    """
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    if source.shape != target.shape or source.ndim != 2 or source.shape[1] != 3 or len(source) == 0:
        raise ValueError(
            f"umeyama_alignment needs two [N x 3] arrays with N > 0, got {source.shape} and {target.shape}"
        )
    mu_s, mu_t = source.mean(axis=0), target.mean(axis=0)
    xs, xt = source - mu_s, target - mu_t
    cov = xt.T @ xs / len(source)  # [3 x 3] target-by-source cross-covariance
    U, D, Vt = np.linalg.svd(cov)
    S = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2] = -1.0
    rotation = (U * S) @ Vt
    scale = 1.0
    if with_scale:
        var_s = float(np.mean(np.sum(xs * xs, axis=1)))
        if var_s <= DEGENERATE_VARIANCE:
            raise ValueError("all source points coincide: the Sim(3) scale is undefined")
        scale = float(np.sum(D * S) / var_s)
    translation = mu_t - scale * rotation @ mu_s
    return Similarity(rotation, translation, scale)
