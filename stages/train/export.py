"""A float16 copy of a backbone checkpoint (the shipped one is stored this way: half the size)."""

from __future__ import annotations

from pathlib import Path

import torch

from manifests import atomic_open
from syncmatch.checkpoint import half_payload, read_payload


def export_half(source: str | Path, destination: str | Path, extra: dict | None = None) -> Path:
    """Write ``source``'s weights in float16 to ``destination`` (atomically); loads with load_checkpoint."""
    payload = half_payload(read_payload(source))
    payload["extra"] = {**payload["extra"], **(extra or {})}
    with atomic_open(destination, "wb") as handle:
        torch.save(payload, handle)
    return Path(destination)
