"""RootSIFT keypoints (OpenCV SIFT, Hellinger-normalised descriptors) lifted to 3D with the depth map."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from stages.common.rgbd import Camera, sample_depth

from .config import FeatureConfig


def rootsift(descriptors: np.ndarray) -> np.ndarray:
    """SIFT descriptors [K x 128] -> RootSIFT (L1-normalise, square root): unit L2 norm, float32."""
    d = np.asarray(descriptors, dtype=np.float32)
    d = d / np.maximum(np.abs(d).sum(axis=1, keepdims=True), 1e-12)
    return np.sqrt(d)


SIFT_OCTAVE_LAYERS = 3  # OpenCV's default; its contrast test is |contrast| * layers >= contrastThreshold


@dataclass(frozen=True)
class _Detections:
    """What one SIFT run found: pixels [K x 2], responses [K] (float32 contrasts), descriptors [K x 128], and a
    canonical order [K] (strongest first, then by position, size and angle: independent of OpenCV's order)."""

    pixels: np.ndarray
    response: np.ndarray
    descriptors: np.ndarray
    order: np.ndarray

    def at_threshold(self, threshold: float) -> "_Detections":
        """The detections a run at the higher contrast ``threshold`` keeps: those that pass SIFT's contrast test
        there. The ``nfeatures`` cap keeps the strongest, which the higher threshold keeps too. SIFT's candidate
        pre-filter (DoG above floor(threshold * 255 / 6)) is the same for both below 0.0235; at 0.04 from 0.02 it
        lets in a rare extra keypoint (one keypoint of about 600 in one of 109 frames of the synthetic suite and
        the TUM sample). At 0.02, 0.01 and 0.005 identical to a direct run on all 109 frames."""
        kept = (self.response * np.float32(SIFT_OCTAVE_LAYERS)).astype(np.float64) >= threshold
        rank = np.empty(len(self.order), dtype=np.int64)
        rank[self.order] = np.arange(len(self.order))
        index = np.flatnonzero(kept)
        return _Detections(self.pixels[index], self.response[index], self.descriptors[index],
                           np.argsort(rank[index], kind="stable"))


def _sift(grey: np.ndarray, threshold: float, config: FeatureConfig) -> _Detections:
    # Detect more than we keep: depth lifting and the edge test remove some.
    sift = cv2.SIFT_create(nfeatures=2 * config.max_keypoints, nOctaveLayers=SIFT_OCTAVE_LAYERS,
                           contrastThreshold=threshold, edgeThreshold=config.edge_threshold,
                           enable_precise_upscale=config.precise_upscale)
    kps, desc = sift.detectAndCompute(grey, None)
    if not kps:
        return _Detections(np.zeros((0, 2)), np.zeros(0, np.float32), np.zeros((0, 128), np.float32),
                           np.zeros(0, np.int64))
    pixels = np.array([k.pt for k in kps], dtype=np.float64)
    response = np.array([k.response for k in kps], dtype=np.float32)
    size = np.array([k.size for k in kps], dtype=np.float32)
    angle = np.array([k.angle for k in kps], dtype=np.float32)
    order = np.lexsort((angle, -size, pixels[:, 1], pixels[:, 0], -response))
    return _Detections(pixels, response, desc, order)


def _lifted(found: _Detections, depth: np.ndarray, camera: Camera, config: FeatureConfig,
            threshold: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, float]:
    """The strongest ``max_keypoints`` detections with valid depth, lifted (detect_lifted's result)."""
    if not len(found.order):
        return (np.zeros((0, 2), np.float32), np.zeros((0, 3), np.float32), np.zeros((0, 128), np.float32), 0,
                threshold)
    z = sample_depth(depth, found.pixels, config.max_depth_jump, config.min_depth_m, config.max_depth_m,
                     config.edge_radius_px)
    keep = found.order[z[found.order] > 0][: config.max_keypoints]
    undistorted = camera.undistort_pixels(found.pixels[keep])
    return (undistorted.astype(np.float32), camera.lift(undistorted, z[keep]).astype(np.float32),
            rootsift(found.descriptors[keep]), len(found.order), threshold)


def detect_lifted(grey: np.ndarray, depth: np.ndarray, camera: Camera, config: FeatureConfig,
                  start_threshold: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, float]:
    """Detect, describe and lift one frame, lowering the SIFT contrast threshold on texture-poor frames.

    The threshold halves from ``contrast_threshold`` (``start_threshold``: from there instead, never above
    it) until at least ``min_keypoints`` are lifted. A start above the previous frame's threshold (the
    extractor starts one step up, so that the threshold can climb back) is not run on its own: the run at
    the step below holds its detections too (:meth:`_Detections.at_threshold`), so each frame costs one SIFT
    run fewer than trying each threshold in turn, with the same keypoints (but for a rare one at 0.04).

    grey: [H x W] uint8, depth: [H x W] metres
    -> (keypoints [K x 2] undistorted px, points [K x 3] camera frame, descriptors [K x 128],
        detected count, contrast threshold used)
    """
    threshold = config.contrast_threshold if start_threshold is None else min(start_threshold, config.contrast_threshold)
    floor = config.contrast_threshold / 2 ** config.threshold_steps
    best: tuple[np.ndarray, np.ndarray, np.ndarray, int, float] | None = None
    cached: tuple[float, _Detections] | None = None  # (threshold, what a run at it found)
    if start_threshold is not None and start_threshold / 2.0 < threshold and threshold / 2.0 >= floor * 0.9999:
        cached = (threshold / 2.0, _sift(grey, threshold / 2.0, config))
    while True:
        if cached is not None and cached[0] == threshold:
            found = cached[1]
        elif cached is not None and cached[0] < threshold:
            found = cached[1].at_threshold(threshold)
        else:
            found = _sift(grey, threshold, config)
        result = _lifted(found, depth, camera, config, threshold)
        if best is None or len(result[0]) > len(best[0]):
            best = result
        if len(result[0]) >= config.min_keypoints or threshold <= floor * 1.0001:
            break
        threshold /= 2.0
    assert best is not None
    return best
