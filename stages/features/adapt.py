"""Features of a later pass on the keypoint path: the same keypoints, descriptors recomputed by a model.

The keypoints, their 3D points and the detector bookkeeping are copied from the earlier pass's store;
only the descriptors go through ``describe`` (e.g. the fine-tuned descriptor of the finetune stage) and
the retrieval vocabulary is rebuilt from them. No image is read again, so the keypoints are exactly
those of the earlier pass.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from stages.common.feature_store import FeatureStore, FeatureStoreWriter
from stages.common.progress import track

from .config import FeatureConfig
from .retrieval import build_vocabulary, word_histograms


def adapt_sequence(source: FeatureStore, source_rows: list[dict], store_dir: Path,
                   describe: Callable[[np.ndarray], np.ndarray], config: FeatureConfig) -> list[dict]:
    """Write ``store_dir`` from ``source`` with descriptors [K x D] -> [K x D'] by ``describe``; returns the
    features manifest rows (``source_rows``: the earlier pass's, in frame order)."""
    rows_by_frame = sorted(source_rows, key=lambda r: r["frame_index"])
    sequence = rows_by_frame[0]["sequence"] if rows_by_frame else "?"
    probe = describe(np.zeros((1, source.descriptors.shape[1]), np.float32))
    writer = FeatureStoreWriter(store_dir, int(probe.shape[1]), config.backend)
    out = []
    try:
        for f in track(range(source.num_frames), f"features {sequence} (adapted)"):
            desc = source.frame_descriptors(f)
            new = describe(desc) if len(desc) else np.zeros((0, probe.shape[1]), np.float32)
            offset = writer.append(source.frame_keypoints(f), source.frame_points(f), new)
            out.append({**rows_by_frame[f], "store": str(Path(store_dir).resolve()), "offset": offset})
        descriptors = writer.descriptors_so_far()
        vocabulary = build_vocabulary(descriptors, config.vocabulary_words, config.seed)
        glob = word_histograms(descriptors, np.array([r["offset"] for r in out], dtype=np.int64),
                               np.array([r["num_keypoints"] for r in out], dtype=np.int64), vocabulary)
        del descriptors
        writer.close(glob)
    except BaseException:
        writer.abort()
        raise
    return out
