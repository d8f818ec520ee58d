"""Backbone checkpoints: state dict + config in one `torch.save` payload (the only IO here).

Weights may be stored in float16 (``save_checkpoint(..., half=True)``, or :func:`half_payload`): they
are converted to the model's float32 parameters on load. Every refusal is a :class:`CheckpointError`
whose message starts with the file name: missing, a folder, empty, truncated or corrupt, another
program's file, a newer or older format version, an unknown or invalid backbone config (another
architecture), or weights that do not fit the stored config.
"""

from __future__ import annotations

import os
from typing import IO, Any

import torch

from .backbone import BackboneConfig, ResNetBackbone

CHECKPOINT_FORMAT = "syncpose.syncmatch.backbone"
CHECKPOINT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint file is missing pieces or was written by something else."""


def backbone_payload(model: ResNetBackbone, extra: dict[str, Any] | None = None, half: bool = False) -> dict[str, Any]:
    """The payload :func:`save_checkpoint` writes (weights on the CPU; floating ones in float16 if ``half``)."""
    payload = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "config": model.config.to_dict(),
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        "extra": dict(extra or {}),
    }
    return half_payload(payload) if half else payload


def half_payload(payload: dict[str, Any]) -> dict[str, Any]:
    """A copy of a checkpoint payload with its floating-point weights in float16 (integers kept)."""
    out = dict(payload)
    out["state_dict"] = {k: v.half() if v.is_floating_point() else v for k, v in payload["state_dict"].items()}
    out["extra"] = {**payload.get("extra", {}), "weights_dtype": "float16"}
    return out


def save_checkpoint(
    model: ResNetBackbone, destination: str | os.PathLike | IO[bytes], extra: dict[str, Any] | None = None,
    half: bool = False,
) -> None:
    """Write model weights and the config that rebuilds it. `extra`: small metadata (plain types)."""
    torch.save(backbone_payload(model, extra, half), destination)


def _name(source: str | os.PathLike | IO[bytes]) -> str:
    return os.fspath(source) if isinstance(source, (str, os.PathLike)) else getattr(source, "name", "<stream>")


def read_payload(source: str | os.PathLike | IO[bytes], map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """The checked payload of a backbone checkpoint (format tag and version), without building a model."""
    name = _name(source)
    if isinstance(source, (str, os.PathLike)):
        if not os.path.exists(source):
            raise CheckpointError(f"{name}: checkpoint file does not exist")
        if os.path.isdir(source):
            raise CheckpointError(f"{name}: is a folder, not a checkpoint file")
        if os.path.getsize(source) == 0:
            raise CheckpointError(f"{name}: checkpoint file is empty")
    try:
        payload = torch.load(source, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises several types for unreadable files
        raise CheckpointError(f"{name}: not a readable torch checkpoint (truncated or corrupt?): {exc}") from exc
    if not isinstance(payload, dict) or "format" not in payload:
        raise CheckpointError(f"{name}: not a syncmatch backbone checkpoint (no format tag: a bare state dict "
                              "or another program's file)")
    if payload["format"] != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{name}: holds a {payload['format']!r} file, not a syncmatch backbone checkpoint "
                              f"({CHECKPOINT_FORMAT!r})")
    version = payload.get("version")
    if not isinstance(version, int):
        raise CheckpointError(f"{name}: unreadable checkpoint version {version!r}")
    if version > CHECKPOINT_VERSION:
        raise CheckpointError(f"{name}: checkpoint format version {version} is newer than this syncpose supports "
                              f"({CHECKPOINT_VERSION}); upgrade syncpose")
    if version < CHECKPOINT_VERSION:
        raise CheckpointError(f"{name}: checkpoint format version {version} is older than {CHECKPOINT_VERSION}; "
                              "it cannot be read by this syncpose")
    if not isinstance(payload.get("state_dict"), dict) or not isinstance(payload.get("config"), dict):
        raise CheckpointError(f"{name}: checkpoint lacks its weights or its backbone config")
    return payload


def _check_weights(name: str, model: ResNetBackbone, state: dict[str, Any]) -> None:
    """Refuse weights of another architecture with a short account of what differs."""
    expected = model.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    shapes = [k for k in expected if k in state and (not isinstance(state[k], torch.Tensor)
                                                       or tuple(state[k].shape) != tuple(expected[k].shape))]
    if not (missing or unexpected or shapes):
        return
    parts = []
    if missing:
        parts.append(f"{len(missing)} missing (e.g. {missing[0]})")
    if unexpected:
        parts.append(f"{len(unexpected)} unexpected (e.g. {unexpected[0]})")
    if shapes:
        k = shapes[0]
        got = tuple(state[k].shape) if isinstance(state[k], torch.Tensor) else type(state[k]).__name__
        parts.append(f"{len(shapes)} of another shape (e.g. {k}: {got}, expected {tuple(expected[k].shape)})")
    raise CheckpointError(f"{name}: weights do not match the stored backbone config (another architecture?): "
                          + "; ".join(parts))


def load_checkpoint(
    source: str | os.PathLike | IO[bytes], map_location: str | torch.device = "cpu"
) -> tuple[ResNetBackbone, dict[str, Any]]:
    """Rebuild the backbone from the stored config and load its weights (float16 ones become float32)
    -> (model, extra)."""
    name = _name(source)
    payload = read_payload(source, map_location)
    config_data = payload["config"]
    unknown = sorted(set(config_data) - set(BackboneConfig.__dataclass_fields__))
    if unknown:
        raise CheckpointError(f"{name}: backbone config has settings this syncpose does not know {unknown} "
                              "(another architecture, or written by a newer syncpose)")
    try:
        config = BackboneConfig.from_dict(config_data)
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{name}: invalid backbone config {config_data!r} ({exc})") from exc
    model = ResNetBackbone(config)
    state = payload["state_dict"]
    _check_weights(name, model, state)
    try:
        model.load_state_dict({k: v.to(model.state_dict()[k].dtype) for k, v in state.items()})
    except RuntimeError as exc:
        raise CheckpointError(f"{name}: weights do not match the stored config ({exc})") from exc
    bad = [k for k, v in model.state_dict().items() if v.is_floating_point() and not torch.isfinite(v).all()]
    if bad:
        raise CheckpointError(f"{name}: weights hold NaN or infinite values (e.g. {bad[0]}): a diverged training run?")
    return model.to(map_location), payload.get("extra", {})
