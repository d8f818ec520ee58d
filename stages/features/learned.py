"""The ``syncmatch`` backend: the library's dense learned features, sampled on valid-depth cells."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from stages.common import InputError
from stages.common.rgbd import Camera, sample_depth
from syncmatch import OUTPUT_STRIDE, BackboneConfig, CheckpointError, ResNetBackbone, load_checkpoint

from .config import RANDOM_INIT, FeatureConfig  # RANDOM_INIT: defined there (no torch); re-exported

log = logging.getLogger("syncpose.features")


def pick_device(name: str) -> torch.device:
    """``auto``: CUDA when present, else CPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


#: The checkpoint shipped in the repository (trained self-supervised on synthetic sequences; README "Training").
SHIPPED_CHECKPOINT = Path(__file__).resolve().parents[2] / "checkpoints" / "syncmatch_synth_v1.pt"


def resolve_checkpoint(checkpoint: str | None) -> Path | None:
    """The checkpoint file a ``FeatureConfig.checkpoint`` value means; None = seeded random initialisation.

    None -> the shipped checkpoint when it exists (else random initialisation, logged); ``"random"`` -> random
    initialisation; anything else is a path.
    """
    if checkpoint == RANDOM_INIT:
        return None
    if checkpoint is None:
        if SHIPPED_CHECKPOINT.is_file():
            return SHIPPED_CHECKPOINT
        log.warning("shipped checkpoint %s is missing: using a seeded random initialisation", SHIPPED_CHECKPOINT)
        return None
    return Path(checkpoint)


def random_backbone(seed: int) -> ResNetBackbone:
    """The default backbone with weights drawn from ``seed`` (the global torch RNG is left as it was)."""
    generator_state = torch.random.get_rng_state()
    torch.manual_seed(seed)
    model = ResNetBackbone(BackboneConfig())
    torch.random.set_rng_state(generator_state)
    return model


def open_checkpoint(path: str | Path) -> ResNetBackbone:
    """A backbone checkpoint (float16 or float32 weights) as a float32 model; bad files -> InputError naming it."""
    path = Path(path)
    try:
        model, _ = load_checkpoint(path)
    except CheckpointError as exc:
        raise InputError(path, str(exc).removeprefix(f"{path}: ")) from exc
    return model


def load_backbone(config: FeatureConfig, device: torch.device) -> ResNetBackbone:
    """The backbone ``config.checkpoint`` names (see :func:`resolve_checkpoint`), in eval mode on ``device``."""
    path = resolve_checkpoint(config.checkpoint)
    model = random_backbone(config.seed) if path is None else open_checkpoint(path)
    return model.to(device).eval()


class LearnedExtractor:
    """Runs the backbone on batches of frames and keeps up to ``max_keypoints`` cells with valid depth."""

    def __init__(self, config: FeatureConfig) -> None:
        self.config = config
        self.device = pick_device(config.device)
        self.model = load_backbone(config, self.device)

    @torch.no_grad()
    def features(self, images: list[np.ndarray]) -> torch.Tensor:
        """images: list of [H x W x 3] uint8 RGB (same size) -> [B x D x h x w] on CPU"""
        batch = torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).float().div_(255.0)
        if self.config.resolution is not None:
            batch = F.interpolate(batch, size=self.config.resolution, mode="bilinear", align_corners=False,
                                  antialias=True)
        return self.model(batch.to(self.device)).float().cpu()

    def lift(self, feats: torch.Tensor, depth: np.ndarray, camera: Camera, frame_seed: int
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        """One frame's feature grid [D x h x w] -> (keypoints [K x 2], points [K x 3], descriptors [K x D], cells)."""
        dim, h, w = feats.shape
        # Centre pixel of each cell in the image the backbone saw, mapped to the full image
        # (pixel-centre convention: y_full = (y_seen + 0.5) * H / H_seen - 0.5).
        seen_h, seen_w = self.config.resolution or (camera.height, camera.width)
        rows = (np.arange(h) * OUTPUT_STRIDE + OUTPUT_STRIDE // 2 + 0.5) * camera.height / seen_h - 0.5
        cols = (np.arange(w) * OUTPUT_STRIDE + OUTPUT_STRIDE // 2 + 0.5) * camera.width / seen_w - 0.5
        vv, uu = np.meshgrid(rows, cols, indexing="ij")
        pixels = np.stack([uu.ravel(), vv.ravel()], axis=1)
        z = sample_depth(depth, pixels, self.config.max_depth_jump, self.config.min_depth_m, self.config.max_depth_m)
        valid = np.nonzero(z > 0)[0]
        if len(valid) > self.config.max_keypoints:
            rng = np.random.default_rng(frame_seed)
            valid = np.sort(rng.choice(valid, size=self.config.max_keypoints, replace=False))
        undistorted = camera.undistort_pixels(pixels[valid])
        desc = feats.reshape(dim, -1)[:, torch.from_numpy(valid)].T.numpy()
        return (undistorted.astype(np.float32), camera.lift(undistorted, z[valid]).astype(np.float32),
                desc.astype(np.float32), h * w)
