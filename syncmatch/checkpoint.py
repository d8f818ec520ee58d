"""Backbone checkpoints: state dict + config in one `torch.save` payload (the only IO here)."""

from __future__ import annotations

import os
from typing import IO, Any

import torch

from .backbone import BackboneConfig, ResNetBackbone

CHECKPOINT_FORMAT = "syncpose.syncmatch.backbone"
CHECKPOINT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint file is missing pieces or was written by something else."""


def save_checkpoint(
    model: ResNetBackbone, destination: str | os.PathLike | IO[bytes], extra: dict[str, Any] | None = None
) -> None:
    """Write model weights and the config that rebuilds it. `extra`: small metadata (plain types)."""
    payload = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "config": model.config.to_dict(),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "extra": dict(extra or {}),
    }
    torch.save(payload, destination)


def load_checkpoint(
    source: str | os.PathLike | IO[bytes], map_location: str | torch.device = "cpu"
) -> tuple[ResNetBackbone, dict[str, Any]]:
    """Rebuild the backbone from the stored config and load its weights -> (model, extra)."""
    name = os.fspath(source) if isinstance(source, (str, os.PathLike)) else getattr(source, "name", "<stream>")
    try:
        payload = torch.load(source, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises several types for unreadable files
        raise CheckpointError(f"{name}: not a readable torch checkpoint ({exc})") from exc
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{name}: not a syncmatch backbone checkpoint (format tag missing)")
    if payload.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{name}: checkpoint version {payload.get('version')} is not {CHECKPOINT_VERSION}")
    model = ResNetBackbone(BackboneConfig.from_dict(payload["config"]))
    try:
        model.load_state_dict(payload["state_dict"])
    except RuntimeError as exc:
        raise CheckpointError(f"{name}: weights do not match the stored config ({exc})") from exc
    return model.to(map_location), payload.get("extra", {})
