"""The match stage for one sequence: candidate pairs registered from their features."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pyarrow as pa

from stages.common.feature_store import FeatureStore
from stages.common.match_store import write_matches
from stages.common.registration import PairRegistration, pair_rows, register_pairs
from stages.common.progress import track

from .candidates import candidate_pairs
from .config import MatchStageConfig  # defined there (no torch); re-exported with the configs it holds
from .geometric import second_chance

log = logging.getLogger("syncpose.match")


def match_sequence(features: pa.Table, matches_path: Path, pass_: int, config: MatchStageConfig, seed: int = 0,
                   frames: pa.Table | None = None) -> tuple[list[dict], dict]:
    """Register the candidate pairs of one sequence; writes the inlier matches to ``matches_path``.

    With the sequence's ``frames`` (their depth maps), close pairs the features could not register get a
    second chance from geometry (:mod:`stages.match.geometric`). Returns the pairs manifest rows and a few
    counts for the log.
    """
    store = FeatureStore.from_manifest(features)
    sequence = features.column("sequence")[0].as_py()
    n = store.num_frames
    reg_conf = config.registration
    usable = store.counts >= reg_conf.min_inliers
    pairs, kinds = candidate_pairs(n, store.global_descriptors, config.candidates, usable)
    ok = usable[pairs[:, 0]] & usable[pairs[:, 1]] if len(pairs) else np.zeros(0, bool)
    regs_by_index: dict[int, PairRegistration] = {}
    todo = np.flatnonzero(ok)
    chunks = [todo[s: s + config.chunk_pairs] for s in range(0, len(todo), config.chunk_pairs)]
    for c, chunk in enumerate(track(chunks, f"match {sequence}")):
        for index, reg in zip(chunk, register_pairs(store, pairs[chunk], reg_conf, seed=seed + c)):
            regs_by_index[int(index)] = reg

    regs = []
    for index, (i, j) in enumerate(pairs.tolist()):
        reg = regs_by_index.get(index)
        if reg is None:
            reg = PairRegistration(i, j, np.eye(4), 0, 0, 0.0, None, 0.0, False, "too few keypoints in a frame")
        regs.append(reg)
    geometric = {"geometric_tried": 0, "geometric_accepted": 0}
    if frames is not None and config.geometric.enabled:
        geometric = second_chance(regs, frames.to_pylist(), store, reg_conf, config.geometric, seed=seed)
    _, offsets = write_matches(matches_path, [r.matches for r in regs])
    rows = pair_rows(regs, sequence, kinds, "match", pass_, offsets)
    accepted = sum(r.accepted for r in regs)
    stats = {"candidates": len(regs), "accepted": accepted,
             "retrieval_accepted": sum(r.accepted and k == "retrieval" for r, k in zip(regs, kinds)), **geometric}
    return rows, stats
