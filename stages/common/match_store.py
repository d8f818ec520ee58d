"""Inlier matches of registered pairs: one flat int32 file per sequence and step, rows [ka, kb].

The pairs manifest gives each pair's ``match_offset`` and ``match_count`` into this file; ``ka`` indexes
the keypoints of frame i and ``kb`` those of frame j in the sequence's feature store.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from manifests import atomic_write_bytes

from .errors import InputError


def write_matches(path: Path, matches: list[np.ndarray]) -> tuple[Path, list[int]]:
    """Concatenate per-pair [M_p x 2] arrays into ``path`` atomically -> (path, offsets per pair)."""
    offsets, total = [], 0
    for m in matches:
        offsets.append(total)
        total += len(m)
    flat = np.concatenate([np.asarray(m, dtype="<i4").reshape(-1, 2) for m in matches]) if matches else np.zeros((0, 2), "<i4")
    atomic_write_bytes(path, np.ascontiguousarray(flat, dtype="<i4").tobytes())
    return path, offsets


def read_matches(path: Path, offsets: np.ndarray, counts: np.ndarray) -> list[np.ndarray]:
    """The per-pair [M_p x 2] arrays stored by :func:`write_matches`."""
    if not path.exists():
        raise InputError(path, "matches file does not exist; re-run the stage that wrote it")
    flat = np.fromfile(path, dtype="<i4")
    if flat.size % 2:
        raise InputError(path, "matches file has an odd number of values (truncated or corrupt)")
    flat = flat.reshape(-1, 2)
    ends = np.asarray(offsets, dtype=np.int64) + np.asarray(counts, dtype=np.int64)
    if len(ends) and int(ends.max(initial=0)) > len(flat):
        raise InputError(path, f"matches file holds {len(flat)} rows, the pairs manifest needs {int(ends.max())}")
    return [flat[int(o): int(o) + int(c)] for o, c in zip(offsets, counts)]
