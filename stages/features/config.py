"""Settings of the features stage."""

from __future__ import annotations

from dataclasses import dataclass

#: ``FeatureConfig.checkpoint`` value asking for the seeded random initialisation.
RANDOM_INIT = "random"


@dataclass
class FeatureConfig:
    """How keypoints are detected, described and lifted to 3D.

    backend: ``rootsift`` (OpenCV SIFT, RootSIFT descriptors) or ``syncmatch`` (the library's learned
    dense features from ``checkpoint``: None = the shipped checkpoint ``checkpoints/syncmatch_synth_v1.pt``,
    ``"random"`` = a seeded random initialisation, else a checkpoint path). With ``rootsift``, ``checkpoint``
    (set by the pipeline for passes after the finetune stage) is a keypoint-descriptor model applied to the
    earlier pass's RootSIFT descriptors (stages.features.adapt); None = plain RootSIFT.
    max_keypoints / min_keypoints: a frame keeps at most max lifted keypoints; rootsift lowers its
    contrast threshold (halving from ``contrast_threshold``, at most ``threshold_steps`` times) until
    at least min keypoints are lifted, so texture-poor frames still get a usable number.
    max_depth_jump: relative depth spread in a 3x3 window above which a keypoint sits on a depth edge.
    edge_radius_px: a keypoint within this many pixels of a depth edge (a step of more than max_depth_jump
    between neighbouring pixels, or missing depth) is not lifted; 1 = the 3x3 test alone.
    precise_upscale: OpenCV's SIFT doubles the image for its first octave with a resize that maps pixel x to
    2x + 0.5 and reports positions / 2, so every keypoint sits 0.25 px right of and below where it was found
    (measured: detections on an image and its mirror differ by 2 x 0.25 px); true asks OpenCV for the
    doubling that maps x to 2x (``enable_precise_upscale``), which removes the shift.
    resolution: (height, width) the learned backbone runs at (None = the image size).
    vocabulary_words: size of the per-sequence visual vocabulary of the retrieval descriptor.
    """

    backend: str = "rootsift"
    max_keypoints: int = 1000
    min_keypoints: int = 500
    contrast_threshold: float = 0.04
    threshold_steps: int = 4
    edge_threshold: float = 10.0
    min_depth_m: float = 0.1
    max_depth_m: float = 10.0
    max_depth_jump: float = 0.05
    edge_radius_px: int = 1
    precise_upscale: bool = False
    checkpoint: str | None = None
    resolution: tuple[int, int] | None = (240, 320)
    batch_size: int = 4
    device: str = "auto"
    vocabulary_words: int = 128
    seed: int = 0

    def __post_init__(self) -> None:
        if self.backend not in ("rootsift", "syncmatch"):
            raise ValueError(f"features backend must be 'rootsift' or 'syncmatch', got {self.backend!r}")
        if not 0 < self.min_keypoints <= self.max_keypoints:
            raise ValueError(f"need 0 < min_keypoints <= max_keypoints, got {self.min_keypoints}, {self.max_keypoints}")
        if self.edge_radius_px < 1:
            raise ValueError(f"features edge_radius_px must be at least 1, got {self.edge_radius_px}")
        if self.resolution is not None:
            self.resolution = tuple(int(v) for v in self.resolution)  # type: ignore[assignment]
