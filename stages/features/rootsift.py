"""RootSIFT keypoints (OpenCV SIFT, Hellinger-normalised descriptors) lifted to 3D with the depth map."""

from __future__ import annotations

import cv2
import numpy as np

from stages.common.rgbd import Camera, sample_depth

from .config import FeatureConfig


def rootsift(descriptors: np.ndarray) -> np.ndarray:
    """SIFT descriptors [K x 128] -> RootSIFT (L1-normalise, square root): unit L2 norm, float32."""
    d = np.asarray(descriptors, dtype=np.float32)
    d = d / np.maximum(np.abs(d).sum(axis=1, keepdims=True), 1e-12)
    return np.sqrt(d)


def detect_lifted(grey: np.ndarray, depth: np.ndarray, camera: Camera, config: FeatureConfig,
                  start_threshold: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, float]:
    """Detect, describe and lift one frame, lowering the SIFT contrast threshold on texture-poor frames.

    ``start_threshold``: where to start instead of ``contrast_threshold`` (never above it).

    grey: [H x W] uint8, depth: [H x W] metres
    -> (keypoints [K x 2] undistorted px, points [K x 3] camera frame, descriptors [K x 128],
        detected count, contrast threshold used)
    """
    threshold = config.contrast_threshold if start_threshold is None else min(start_threshold, config.contrast_threshold)
    floor = config.contrast_threshold / 2 ** config.threshold_steps
    best: tuple[np.ndarray, np.ndarray, np.ndarray, int, float] | None = None
    while True:
        # Detect more than we keep: depth lifting and the edge test remove some.
        sift = cv2.SIFT_create(nfeatures=2 * config.max_keypoints, contrastThreshold=threshold,
                               edgeThreshold=config.edge_threshold)
        kps, desc = sift.detectAndCompute(grey, None)
        found = len(kps)
        if found:
            pixels = np.array([k.pt for k in kps], dtype=np.float64)
            response = np.array([k.response for k in kps])
            z = sample_depth(depth, pixels, config.max_depth_jump, config.min_depth_m, config.max_depth_m)
            keep = np.nonzero(z > 0)[0]
            keep = keep[np.argsort(-response[keep], kind="stable")[: config.max_keypoints]]
            undistorted = camera.undistort_pixels(pixels[keep])
            result = (undistorted.astype(np.float32), camera.lift(undistorted, z[keep]).astype(np.float32),
                      rootsift(desc[keep]), found, threshold)
        else:
            result = (np.zeros((0, 2), np.float32), np.zeros((0, 3), np.float32), np.zeros((0, 128), np.float32),
                      0, threshold)
        if best is None or len(result[0]) > len(best[0]):
            best = result
        if len(result[0]) >= config.min_keypoints or threshold <= floor * 1.0001:
            break
        threshold /= 2.0
    assert best is not None
    return best
