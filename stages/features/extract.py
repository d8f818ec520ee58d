"""Features of one sequence: every frame detected, described and lifted, written as one feature store.

RootSIFT frames are independent but for one thing: a frame starts its contrast-threshold search one step
above where the previous frame ended (a texture-poor stretch does not redo the same failed detections). With
a CPU budget above one core (:mod:`stages.common.cpus`: the unit runs alone in its process) the frames are
extracted in chunks on threads (OpenCV releases the GIL), each chunk starting as if its previous frame had
needed no lowering; in frame order, a chunk whose previous frame did need one is repaired: its frames are
detected again with the true start until a frame ends on the threshold it had ended on anyway (from there
on every start agrees). So the store and the manifest rows are those of the one-thread extraction, exactly.
"""

from __future__ import annotations

import logging
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pyarrow as pa

from stages.common import InputError
from stages.common.cpus import cpu_budget
from stages.common.feature_store import FeatureStoreWriter
from stages.common.progress import track
from stages.common.rgbd import Camera, load_colour, load_depth, load_grey

from .config import FeatureConfig
from .retrieval import build_vocabulary, word_histograms
from .rootsift import detect_lifted

log = logging.getLogger("syncpose.features")

CHUNK_FRAMES = 16  # frames per parallel chunk: small enough to balance two threads over a short sequence
Detection = tuple[np.ndarray, np.ndarray, np.ndarray, int, float]  # detect_lifted's result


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
            for k, (kp, pts, desc, found, thr) in enumerate(_detect_all(rows_in, config, sequence)):
                row = rows_in[k]  # the generator runs to its end (its clean-up included)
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


def _detect(row: dict, config: FeatureConfig, start: float | None) -> Detection:
    return detect_lifted(load_grey(row), load_depth(row), Camera.from_row(row), config, start_threshold=start)


def _next_start(threshold: float | None) -> float | None:
    """Start one step above where the previous frame ended; the threshold can climb back."""
    return None if threshold is None else 2.0 * threshold


def _detect_chunk(rows: list[dict], config: FeatureConfig, start: float | None) -> list[Detection]:
    out = []
    for row in rows:
        out.append(_detect(row, config, start))
        start = _next_start(out[-1][4])
    return out


def _detect_all(rows: list[dict], config: FeatureConfig, sequence: str, threads: int | None = None,
                chunk: int | None = None):
    """Every frame's detection in frame order (a generator), on ``threads`` threads (default: the CPU budget)
    in chunks of ``chunk`` frames (default CHUNK_FRAMES)."""
    threads = cpu_budget() if threads is None else threads
    chunk = CHUNK_FRAMES if chunk is None else chunk
    if threads <= 1 or len(rows) < 2 * chunk:
        yield from _detect_chunk(track(rows, f"features {sequence}"), config, None)
        return
    import cv2

    bounds = [(s, min(s + chunk, len(rows))) for s in range(0, len(rows), chunk)]
    saved = cv2.getNumThreads()
    cv2.setNumThreads(1)  # the chunks are the parallelism; OpenCV's own threads would only compete
    repaired = 0
    try:
        with ThreadPoolExecutor(threads, thread_name_prefix="features") as pool:
            pending: deque[Future] = deque()
            todo = iter(bounds)

            def refill() -> None:  # at most threads + 1 chunks ahead: memory stays bounded
                while len(pending) < threads + 1:
                    nxt = next(todo, None)
                    if nxt is None:
                        return
                    pending.append(pool.submit(_detect_chunk, rows[nxt[0]: nxt[1]], config, None))

            refill()
            previous: float | None = None  # the true threshold of the frame before the chunk
            for s, e in track(bounds, f"features {sequence} ({threads} threads)"):
                guessed = pending.popleft().result()
                refill()
                start = _next_start(previous)
                if start is not None and start < config.contrast_threshold:
                    # The chunk was started as if at the full threshold: redo frames with the true start
                    # until one ends where its guess ended (then every later start is the same).
                    for k in range(len(guessed)):
                        detection = _detect(rows[s + k], config, start)
                        repaired += 1
                        same = detection[4] == guessed[k][4]
                        guessed[k] = detection
                        if same:
                            break
                        start = _next_start(detection[4])
                yield from guessed
                previous = guessed[-1][4]
    finally:
        cv2.setNumThreads(saved)
    if repaired:
        log.debug("%s: %d frame(s) detected again at chunk starts", sequence, repaired)


def _row(frame: dict, config: FeatureConfig, offset: int, kept: int, found: int, threshold: float | None,
         store_dir: Path) -> dict:
    return {"sequence": frame["sequence"], "frame_index": int(frame["index"]), "backend": config.backend,
            "store": str(Path(store_dir).resolve()), "offset": offset, "num_keypoints": kept,
            "num_detected": found, "detect_threshold": threshold}
