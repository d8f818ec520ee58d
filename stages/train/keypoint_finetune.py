"""Fine-tune the keypoint descriptor on one dataset from its own pass-0 registrations (no pose labels).

:func:`finetune_keypoints` gathers geometric positives from every sequence's pass-0 poses
(:mod:`.keypoint_pairs`), trains one :class:`~.keypoint_descriptor.ResidualDescriptor` for the dataset and
measures it on each sequence's held-aside frame pairs: those pairs are registered (the match stage's
registration: ratio test, WP-RANSAC, inlier refits) with plain RootSIFT and with the adapted
descriptors, and their inlier counts and residuals go into ``holdout.parquet`` beside the checkpoint
(the quality manifest of pass 1 carries them). Nothing here reads ground truth.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from manifests import read_manifest, write_manifest
from manifests.schemas import register_schema
from stages.common.feature_store import FeatureStore
from stages.common.registration import PairRegistration, RegistrationConfig, register_pairs

from .keypoint_descriptor import (
    DescriptorTrainResult,
    KeypointFinetuneConfig,
    ResidualDescriptor,
    describe,
    load_descriptor_checkpoint,
    train_descriptor,
)
from .keypoint_pairs import Positives, geometric_positives, holdout_pairs, training_pairs

log = logging.getLogger("syncpose.train")

HOLDOUT_FILE = "holdout.parquet"
DESCRIPTOR_HOLDOUT = pa.schema([
    pa.field("sequence", pa.string(), nullable=False),
    pa.field("pairs", pa.int32(), nullable=False),  # held-aside frame pairs registered
    pa.field("positives", pa.int32(), nullable=False),  # their geometric correspondences (loss only)
    pa.field("inliers_rootsift", pa.float64()),  # median inlier count over the pairs
    pa.field("inliers_adapted", pa.float64()),
    pa.field("residual_rootsift_m", pa.float64()),  # median inlier residual over the pairs with inliers
    pa.field("residual_adapted_m", pa.float64()),
    pa.field("accepted_rootsift", pa.int32(), nullable=False),  # pairs the registration accepted
    pa.field("accepted_adapted", pa.int32(), nullable=False),
])
register_schema("descriptor_holdout", DESCRIPTOR_HOLDOUT)

#: The quality manifest's columns filled from the held-aside table (quality column -> holdout column).
QUALITY_HOLDOUT_COLUMNS = {
    "adapt_holdout_pairs": "pairs", "adapt_inliers_rootsift": "inliers_rootsift",
    "adapt_inliers_adapted": "inliers_adapted", "adapt_residual_rootsift_m": "residual_rootsift_m",
    "adapt_residual_adapted_m": "residual_adapted_m"}


@dataclass
class SequenceInput:
    """One sequence's pass-0 output: its feature store, poses [N x 4 x 4] (world_from_cam), registered [N]
    bool (frames a pair registered, not interpolated) and intrinsics [N x 4] (fx, fy, cx, cy)."""

    name: str
    store: FeatureStore
    world_from_cam: np.ndarray
    registered: np.ndarray
    intrinsics: np.ndarray


@dataclass
class FinetuneOutcome:
    train: DescriptorTrainResult
    holdout: list[dict]
    positives: int
    frame_pairs: int


class RowStack:
    """Several sequences' descriptor arrays ([K_s x D] memory maps) addressed as one [sum K_s x D] array,
    without copying them: fancy row indexing gathers (as float32), a slice must lie inside one array."""

    def __init__(self, arrays: list[np.ndarray]) -> None:
        self.arrays = arrays
        self.starts = np.cumsum([0] + [len(a) for a in arrays]).astype(np.int64)
        self.shape = (int(self.starts[-1]), int(arrays[0].shape[1]) if arrays else 128)

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, key: slice | np.ndarray) -> np.ndarray:
        if isinstance(key, slice):
            k = int(np.searchsorted(self.starts, key.start, side="right") - 1)
            return np.asarray(self.arrays[k][key.start - self.starts[k]: key.stop - self.starts[k]])
        rows = np.asarray(key, dtype=np.int64)
        out = np.empty((len(rows), self.shape[1]), dtype=np.float32)
        which = np.searchsorted(self.starts, rows, side="right") - 1
        for k in np.unique(which):
            pick = which == k
            out[pick] = self.arrays[k][rows[pick] - self.starts[k]]
        return out


class _AdaptedRows:
    """A store's descriptors seen through the model, computed for the rows asked for (a slice)."""

    def __init__(self, base: np.ndarray, model: ResidualDescriptor) -> None:
        self.base, self.model = base, model
        self.shape = (len(base), model.dim)

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, key: slice) -> np.ndarray:
        return describe(self.model, np.asarray(self.base[key])).astype(np.float16)


def adapted_store(store: FeatureStore, model: ResidualDescriptor) -> FeatureStore:
    """The same store with the model's descriptors (float16, as the features stage stores them), computed
    frame by frame when registration reads them: nothing of the size of the store is held in memory."""
    return dataclasses.replace(store, descriptors=_AdaptedRows(store.descriptors, model))  # type: ignore[arg-type]


def _summary(regs: list[PairRegistration]) -> tuple[float | None, float | None, int]:
    inliers = [r.num_inliers for r in regs]
    residuals = [r.residual_m for r in regs if r.residual_m is not None]
    return (float(np.median(inliers)) if inliers else None, float(np.median(residuals)) if residuals else None,
            sum(r.accepted for r in regs))


def held_aside_pairs(seq: SequenceInput, config: KeypointFinetuneConfig) -> np.ndarray:
    """[P x 2] frame pairs of ``seq`` held aside from training (registered frames with keypoints)."""
    usable = seq.registered & (seq.store.counts > 0)
    return holdout_pairs(usable, config.holdout_every, config.holdout_gaps, config.holdout_pairs)


def validation_pairs(count: int, every: int, most: int) -> np.ndarray:
    """[count] bool: the training frame pairs that choose among the models (never the held-aside ones):
    every ``every``-th (none when ``every`` < 2), at most ``most`` of them, evenly spread (each model score
    matches every one of them, so its cost stays bounded on a large dataset); the others train."""
    chosen = np.flatnonzero(np.arange(count) % max(every, 1) == max(every, 1) - 1) if every >= 2 else np.zeros(0, int)
    if len(chosen) > most:
        chosen = chosen[np.round(np.linspace(0, len(chosen) - 1, most)).astype(int)]
    mask = np.zeros(count, dtype=bool)
    mask[chosen] = True
    return mask


def finetune_keypoints(sequences: list[SequenceInput], out_dir: Path, config: KeypointFinetuneConfig,
                       registration: RegistrationConfig, seed: int, budget_s: float, run_fingerprint: str,
                       meta: dict | None = None) -> FinetuneOutcome:
    """Train the dataset's descriptor in ``out_dir`` (checkpoint.pt, state.pt, holdout.parquet)."""
    train_parts, held_parts, offsets, descriptors = [], [], [], []
    base = 0
    for k, seq in enumerate(sequences):
        usable = seq.registered & (seq.store.counts > 0)
        pairs = training_pairs(usable, config.holdout_every, config.gaps, config.max_frame_pairs, seed + k)
        pos = geometric_positives(seq.store, seq.world_from_cam, seq.intrinsics, pairs, config.pixel_tol,
                                  config.depth_tol, config.min_positives, config.max_positives_per_pair, seed + k)
        held = geometric_positives(seq.store, seq.world_from_cam, seq.intrinsics, held_aside_pairs(seq, config),
                                   config.pixel_tol, config.depth_tol, 2, config.max_positives_per_pair, seed + k)
        log.info("%s: %d positives from %d of %d frame pairs (gaps %s); %d held-aside positives", seq.name, len(pos),
                 len(pos.frame_pairs), len(pairs), ",".join(map(str, config.gaps)), len(held))
        train_parts.append(pos)
        held_parts.append(held)
        offsets.append(base)
        descriptors.append(seq.store.descriptors)
        base += len(seq.store.descriptors)
    stacked = RowStack(descriptors)
    everything = Positives.concat(train_parts, offsets)
    is_val = validation_pairs(len(everything.frame_pairs), config.validation_every, config.max_validation_pairs)
    positives, validation = everything.select_pairs(~is_val), everything.select_pairs(is_val)
    heldout = Positives.concat(held_parts, offsets)
    steps = config.step_budget(sum(int(seq.store.num_frames) for seq in sequences))
    result = train_descriptor(stacked, positives, out_dir, config, seed, budget_s, heldout=heldout,
                              run_fingerprint=run_fingerprint, meta=meta,
                              validation=validation if len(validation) else None, steps=steps)
    model, _ = load_descriptor_checkpoint(result.checkpoint)  # what pass 1 will load, not the in-memory copy
    rows = []
    for seq, held in zip(sequences, held_parts):
        pairs = held_aside_pairs(seq, config)
        plain = register_pairs(seq.store, pairs, registration, seed=seed) if len(pairs) else []
        adapted = register_pairs(adapted_store(seq.store, model), pairs, registration, seed=seed) if len(pairs) else []
        (inl_p, res_p, acc_p), (inl_a, res_a, acc_a) = _summary(plain), _summary(adapted)
        rows.append({"sequence": seq.name, "pairs": len(pairs), "positives": len(held), "inliers_rootsift": inl_p,
                     "inliers_adapted": inl_a, "residual_rootsift_m": res_p, "residual_adapted_m": res_a,
                     "accepted_rootsift": acc_p, "accepted_adapted": acc_a})
        log.info("%s: held-aside pairs %d: median inliers %s -> %s, accepted %d -> %d", seq.name, len(pairs), inl_p,
                 inl_a, acc_p, acc_a)
    write_manifest("descriptor_holdout", rows, Path(out_dir) / HOLDOUT_FILE, {"fingerprint": run_fingerprint})
    return FinetuneOutcome(result, rows, len(positives), len(positives.frame_pairs))


def holdout_quality(checkpoint: str | Path, sequence: str) -> dict:
    """The quality columns of ``sequence`` from the held-aside table beside a descriptor checkpoint
    (all None when the table or the sequence's row is missing)."""
    path = Path(checkpoint).parent / HOLDOUT_FILE
    empty = {k: None for k in QUALITY_HOLDOUT_COLUMNS}
    if not path.is_file():
        return empty
    rows = [r for r in read_manifest(path, "descriptor_holdout").to_pylist() if r["sequence"] == sequence]
    return {k: rows[0][v] for k, v in QUALITY_HOLDOUT_COLUMNS.items()} if rows else empty
