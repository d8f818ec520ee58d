"""Features of one sequence: every frame detected, described and lifted, written as one feature store."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pyarrow as pa

from stages.common import InputError
from stages.common.feature_store import FeatureStoreWriter
from stages.common.progress import track
from stages.common.rgbd import Camera, load_colour, load_depth, load_grey

from .config import FeatureConfig
from .retrieval import build_vocabulary, word_histograms
from .rootsift import detect_lifted

log = logging.getLogger("syncpose.features")


def extract_sequence(frames: pa.Table, store_dir: Path, config: FeatureConfig) -> list[dict]:
    """Detect and lift the keypoints of every frame into ``store_dir``; returns the features manifest rows.

    A frame with no usable keypoint (no valid depth, no texture) gets an empty row, not an error: the
    match stage treats it as unregistered and the sync stage poses it by interpolation.
    """
    rows_in = frames.to_pylist()
    if not rows_in:
        raise InputError(store_dir, "the sequence has no frames")
    sequence = rows_in[0]["sequence"]
    dim = 128
    learned = None
    if config.backend == "syncmatch":
        from .learned import LearnedExtractor  # the backbone is only built for the learned backend

        learned = LearnedExtractor(config)
        dim = learned.model.config.feature_dim
    writer = FeatureStoreWriter(store_dir, dim, config.backend)
    out: list[dict] = []
    try:
        if learned is None:
            thr = None
            for row in track(rows_in, f"features {sequence}"):
                camera = Camera.from_row(row)
                # Start one step above where the previous frame ended: a texture-poor stretch does not
                # redo the same failed detections on every frame, and the threshold can climb back.
                start = None if thr is None else 2.0 * thr
                kp, pts, desc, found, thr = detect_lifted(load_grey(row), load_depth(row), camera, config,
                                                          start_threshold=start)
                out.append(_row(row, config, writer.append(kp, pts, desc), len(kp), found, thr, store_dir))
        else:
            batches = [rows_in[s: s + config.batch_size] for s in range(0, len(rows_in), config.batch_size)]
            for batch in track(batches, f"features {sequence}"):
                feats = learned.features([load_colour(r) for r in batch])
                for row, grid in zip(batch, feats):
                    kp, pts, desc, cells = learned.lift(grid, load_depth(row), Camera.from_row(row),
                                                        config.seed * 1_000_003 + int(row["index"]))
                    out.append(_row(row, config, writer.append(kp, pts, desc), len(kp), cells, None, store_dir))
        offsets = np.array([r["offset"] for r in out], dtype=np.int64)
        counts = np.array([r["num_keypoints"] for r in out], dtype=np.int64)
        descriptors = writer.descriptors_so_far()
        vocabulary = build_vocabulary(descriptors, config.vocabulary_words, config.seed)
        glob = word_histograms(descriptors, offsets, counts, vocabulary)
        del descriptors
        writer.close(glob)
    except BaseException:
        writer.abort()
        raise
    poor = sum(r["num_keypoints"] < config.min_keypoints for r in out)
    if poor:
        log.info("%s: %d of %d frames have fewer than %d lifted keypoints", sequence, poor, len(out), config.min_keypoints)
    return out


def _row(frame: dict, config: FeatureConfig, offset: int, kept: int, found: int, threshold: float | None,
         store_dir: Path) -> dict:
    return {"sequence": frame["sequence"], "frame_index": int(frame["index"]), "backend": config.backend,
            "store": str(Path(store_dir).resolve()), "offset": offset, "num_keypoints": kept,
            "num_detected": found, "detect_threshold": threshold}
