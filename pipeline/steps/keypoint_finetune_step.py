"""The finetune stage on the keypoint path: a per-dataset descriptor adapted from pass 0's own geometry.

One unit for the run (sequence ``all``), after pass ``k``: every sequence with pass-k poses contributes
geometric positives (its pass-k feature store, poses and intrinsics; no ground truth is read), one
:class:`stages.train.ResidualDescriptor` is trained for the dataset, and each sequence's held-aside
frame pairs are registered with and without it. Outputs:

    <run>/artifacts/checkpoints/rootsift-pass<k+1>/<fingerprint>/checkpoint.pt   the descriptor model
                                                        (+ state.pt for resuming, holdout.parquet)
    <run>/manifests/checkpoints/rootsift-pass<k+1>.parquet                   ``checkpoints`` manifest

Pass k+1's features load the checkpoint and recompute the descriptors of pass k's keypoints. The time
spent training is bounded by ``keypoint_finetune.budget_s`` (or ``budget_share`` of pass k's estimator
time); the unit's summary prints its cost as a share of that time.
"""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from manifests import column_to_matrices, read_manifest, read_metadata, write_manifest
from stages.common.feature_store import FeatureStore
from stages.train.config import KeypointFinetuneConfig

from ..context import RunContext, manifest_fingerprint
from ..fingerprint import fingerprint, to_plain
from ..runner import Stage, Unit, UnitResult, unplannable_unit
from .finetune_step import ALL_SEQUENCES, checkpoints_manifest, checkpoints_root, finetune_label

if TYPE_CHECKING:
    from stages.train.keypoint_finetune import SequenceInput

log = logging.getLogger("syncpose.pipeline")


def keypoint_config(ctx: RunContext) -> KeypointFinetuneConfig:
    conf = getattr(ctx.config.estimate, "keypoint_finetune", None)
    return conf if isinstance(conf, KeypointFinetuneConfig) else KeypointFinetuneConfig()


class KeypointFinetuneStep(Stage):
    """Fine-tune the keypoint descriptor after pass ``pass_`` for pass ``pass_ + 1``."""

    name = "finetune"

    def __init__(self, ctx: RunContext, pass_: int = 0) -> None:
        self.ctx = ctx
        self.pass_ = pass_
        self.conf = keypoint_config(ctx)
        self.label = finetune_label(ctx, pass_)
        self.source = f"{ctx.config.estimate.features.backend}-pass{pass_}"
        self.params = {"label": self.label, "pass": pass_}

    def effective_config(self) -> dict[str, Any]:
        return {"label": self.label, "keypoint_finetune": self.conf, "from": self.source, "seed": self.ctx.config.seed}

    def sequences(self) -> list[str]:
        """Ingested sequences whose pass has features and poses (the others cannot teach anything)."""
        layout = self.ctx.layout
        return [s for s in self.ctx.ingested_sequences()
                if layout.features(self.source, s).exists() and layout.poses(self.source, s).exists()]

    def settings(self) -> dict[str, Any]:
        return {"keypoint_finetune": self.conf.identity(), "registration": self.ctx.config.estimate.match.registration,
                "seed": self.ctx.config.seed, "pass": self.pass_}

    def _inputs(self, sequences: list[str]) -> dict[str, str]:
        layout = self.ctx.layout
        inputs = {}
        for s in sequences:
            inputs[f"frames/{s}"] = manifest_fingerprint(layout.frames(s))
            inputs[f"features/{s}"] = manifest_fingerprint(layout.features(self.source, s))
            inputs[f"poses/{s}"] = manifest_fingerprint(layout.poses(self.source, s))
        return inputs

    def plan(self) -> list[Unit]:
        if not self.conf.enabled:
            log.info("Skipping finetune: keypoint_finetune.enabled is false")
            return []
        sequences = self.sequences()
        if not sequences:
            log.info("Skipping finetune: no sequence has %s poses", self.source)
            return []
        try:
            return [self._unit(sequences)]
        except Exception as exc:  # noqa: BLE001 - an unreadable input fails the unit, visibly
            return [unplannable_unit(self.name, ALL_SEQUENCES, exc, self.label, self.params)]

    def _unit(self, sequences: list[str]) -> Unit:
        inputs = self._inputs(sequences)
        settings = self.settings()
        fp = fingerprint(self.name, settings, inputs)
        out_dir = checkpoints_root(self.ctx, self.label) / fp
        manifest = checkpoints_manifest(self.ctx, self.label)
        data_fp = hashlib.sha256(json.dumps(inputs, sort_keys=True).encode()).hexdigest()[:32]

        def work() -> UnitResult:
            from stages.train.keypoint_descriptor import file_sha256
            from stages.train.keypoint_finetune import finetune_keypoints

            start = time.perf_counter()
            loaded = [self._load(s) for s in sequences]
            estimator_s = sum(self._estimator_runtime(s) for s in sequences)
            budget = self.conf.budget_s if self.conf.budget_s is not None else max(
                self.conf.min_budget_s, self.conf.budget_share * estimator_s)
            outcome = finetune_keypoints(loaded, out_dir, self.conf, self.ctx.config.estimate.match.registration,
                                         self.ctx.config.seed, budget, run_fingerprint=fp,
                                         meta={"label": self.label, "data_fingerprint": data_fp})
            result = outcome.train
            row = {"label": self.label, "path": str(result.checkpoint.resolve()), "sha256": file_sha256(result.checkpoint),
                   "parent": self.ctx.config.estimate.features.backend, "parent_sha256": None, "steps": result.steps,
                   "data_fingerprint": data_fp, "sequences": sequences,
                   "num_frames": int(sum(s.store.num_frames for s in loaded)), "final_loss": result.final_loss,
                   "heldout_loss": result.heldout_loss, "height": 0, "width": 0, "views": 2, "batch": self.conf.batch,
                   "lr": self.conf.lr, "seed": self.ctx.config.seed, "device": "cpu",
                   "train_seconds": result.train_seconds, "created_at": datetime.now(timezone.utc).isoformat()}
            seconds = time.perf_counter() - start
            path = write_manifest("checkpoints", [row], manifest,
                                  {"fingerprint": fp, "settings": json.dumps(to_plain(settings), sort_keys=True),
                                   "runtime_s": f"{seconds:.3f}", "estimator_runtime_s": f"{estimator_s:.3f}"})
            for stale in checkpoints_root(self.ctx, self.label).iterdir():
                if stale.is_dir() and stale.name != fp:
                    log.info("%s: removing the checkpoint of an earlier fine-tuning, %s", self.label, stale)
                    shutil.rmtree(stale, ignore_errors=True)
            share = f"{100 * seconds / estimator_s:.0f}%" if estimator_s > 0 else "n/a"
            loss = "n/a" if result.final_loss is None else f"{result.final_loss:.4f}"
            held = ("n/a" if result.heldout_loss is None or result.heldout_loss_before is None
                    else f"{result.heldout_loss_before:.3f} -> {result.heldout_loss:.3f}")
            chosen = ("" if result.best_step is None else f", validation matches {result.score_rootsift} (RootSIFT) -> "
                      f"{result.score_best} (kept the model of step {result.best_step})")
            return UnitResult([out_dir, path],
                              f"{result.steps} steps on {outcome.positives} positives from {outcome.frame_pairs} frame "
                              f"pairs of {len(sequences)} sequences (resumed at {result.resumed_from}), final loss "
                              f"{loss}, held-aside loss {held}{chosen}; {seconds:.1f} s = {share} of the estimator's "
                              f"{estimator_s:.1f} s")

        return Unit(self.name, ALL_SEQUENCES, fp, work, qualifier=self.label, params=self.params)

    def _load(self, sequence: str) -> SequenceInput:
        from stages.train.keypoint_finetune import SequenceInput

        layout = self.ctx.layout
        frames = read_manifest(layout.frames(sequence), "frames")
        store = FeatureStore.from_manifest(read_manifest(layout.features(self.source, sequence), "features"))
        poses = read_manifest(layout.poses(self.source, sequence), "poses").sort_by("frame_index")
        world_from_cam, _ = column_to_matrices(poses.column("world_from_cam"))
        registered = np.array([k != "interpolated" for k in poses.column("pose_kind").to_pylist()])
        intrinsics = np.stack([frames.column(c).to_numpy() for c in ("fx", "fy", "cx", "cy")], axis=1)
        return SequenceInput(sequence, store, world_from_cam, registered, intrinsics.astype(np.float64))

    def _estimator_runtime(self, sequence: str) -> float:
        """The pass's estimator time on the sequence (features + match + sync + refine, from refine's record)."""
        try:
            return float(read_metadata(self.ctx.layout.poses(self.source, sequence)).get("runtime_s", 0.0))
        except Exception:  # noqa: BLE001 - a missing number only changes the default budget
            return 0.0

    def checkpoint_path(self) -> Path | None:
        """Where this step's descriptor checkpoint is (or will be); None when the stage is off or the pass
        has no poses yet."""
        if not self.conf.enabled:
            return None
        sequences = self.sequences()
        if not sequences:
            return None
        try:
            fp = fingerprint(self.name, self.settings(), self._inputs(sequences))
        except Exception:  # noqa: BLE001 - inputs not written yet (a dry run)
            return None
        return checkpoints_root(self.ctx, self.label) / fp / "checkpoint.pt"
