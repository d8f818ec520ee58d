"""The finetune stage: adapt the learned features to the run's own sequences, for the next pass.

One unit for the whole run (sequence ``all``): ``stages.train.train`` starts from the checkpoint the pass
just used (``estimate.features.checkpoint``: None = the shipped one, ``"random"`` = seeded random
initialisation) and trains on clips of every ingested sequence, self-supervised: the frames manifests'
ground-truth column is dropped before training, so no pose label is read. Its outputs:

    <run>/artifacts/checkpoints/<label>/<fingerprint>/checkpoint.pt   the tuned backbone (+ state.pt,
                                                                      history/evaluation Parquet, curves.png)
    <run>/manifests/checkpoints/<label>.parquet                       ``checkpoints`` manifest (one row)

with ``<label>`` = ``<backend>-pass<k+1>`` for ``FinetuneStep(ctx, pass_=k)`` (the pass that will use it).
The folder is named by the unit's fingerprint, so a changed parent, data or setting gives a new path, and
pass k+1's features (whose fingerprint holds the checkpoint path) are recomputed. A kill during training
leaves ``state.pt`` of the last checkpoint; the rerun resumes from it and ends as an uninterrupted run.
"""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
from pathlib import Path
from typing import Any

from manifests import read_manifest, write_manifest
from stages.common import InputError
from stages.features.config import RANDOM_INIT
from stages.train.config import FinetuneConfig

from ..context import RunContext, manifest_fingerprint
from ..fingerprint import fingerprint, to_plain
from ..runner import Resources, Stage, Unit, UnitResult, unplannable_unit

log = logging.getLogger("syncpose.pipeline")

ALL_SEQUENCES = "all"
LEARNED_BACKEND = "syncmatch"
KEYPOINT_BACKEND = "rootsift"


def finetune_label(ctx: RunContext, pass_: int) -> str:
    """Label of the checkpoint ``FinetuneStep(ctx, pass_)`` writes: the pass that uses it."""
    return f"{ctx.config.estimate.features.backend}-pass{pass_ + 1}"


def finetune_config(ctx: RunContext) -> FinetuneConfig:
    """``estimate.finetune`` of the run's config (the default settings until the config carries it)."""
    conf = getattr(ctx.config.estimate, "finetune", None)
    return conf if isinstance(conf, FinetuneConfig) else FinetuneConfig()


def checkpoints_root(ctx: RunContext, label: str) -> Path:
    return ctx.layout.root / "artifacts" / "checkpoints" / label


def checkpoints_manifest(ctx: RunContext, label: str) -> Path:
    return ctx.layout.manifests / "checkpoints" / f"{label}.parquet"


class FinetuneStep(Stage):
    """Fine-tune after pass ``pass_`` for pass ``pass_ + 1`` (nothing to do for the rootsift backend)."""

    name = "finetune"

    def __init__(self, ctx: RunContext, pass_: int = 0) -> None:
        self.ctx = ctx
        self.pass_ = pass_
        self.conf = finetune_config(ctx)
        self.features = ctx.config.estimate.features
        self.label = finetune_label(ctx, pass_)
        self.params = {"label": self.label, "pass": pass_}

    @property
    def learned(self) -> bool:
        return self.features.backend == LEARNED_BACKEND

    def resources(self) -> Resources:
        """Training wants both CPU cores, and a GPU where there is one (``device`` auto) or must (``cuda``)."""
        device = self.conf.device
        return Resources(cpus=2.0, gpu="required" if device.startswith("cuda") else "auto" if device == "auto" else "none")

    def parent(self) -> Path | None:
        """The checkpoint the pass used (None: seeded random initialisation); missing -> InputError."""
        from stages.features.learned import resolve_checkpoint

        path = resolve_checkpoint(self.features.checkpoint)
        if path is not None and not path.is_file():
            raise InputError(path, "checkpoint file does not exist (estimate.features.checkpoint)")
        return path

    def settings(self) -> dict[str, Any]:
        from stages.train.loop import pick_device  # torch: only for the learned backend, which trains

        on_cuda = pick_device(self.conf.device).type == "cuda"
        return {"train": self.conf.train_config(on_cuda, self.ctx.config.seed), "features_seed": self.features.seed}

    def effective_config(self) -> dict[str, Any]:
        return {"label": self.label, "finetune": self.conf, "parent": self.features.checkpoint or "shipped",
                "seed": self.ctx.config.seed}

    def plan(self) -> list[Unit]:
        if not self.learned:
            log.info("Skipping finetune: the %s backend has no learned features", self.features.backend)
            return []
        sequences = self.ctx.ingested_sequences()
        if not sequences:
            return []
        try:
            return [self._unit(sequences)]
        except Exception as exc:  # noqa: BLE001 - an unreadable input fails the unit, visibly
            return [unplannable_unit(self.name, ALL_SEQUENCES, exc, self.label, self.params)]

    def _inputs(self, sequences: list[str]) -> tuple[dict[str, str], Path | None, str | None]:
        from stages.train.loop import file_sha256

        layout = self.ctx.layout
        inputs = {f"frames/{s}": manifest_fingerprint(layout.frames(s)) for s in sequences}
        parent = self.parent()
        parent_sha = file_sha256(parent) if parent is not None else None
        return inputs, parent, parent_sha

    def _unit(self, sequences: list[str]) -> Unit:
        inputs, parent, parent_sha = self._inputs(sequences)
        settings = self.settings()
        fp = fingerprint(self.name, {**settings, "parent_sha256": parent_sha, "pass": self.pass_}, inputs)
        out_dir = checkpoints_root(self.ctx, self.label) / fp
        manifest = checkpoints_manifest(self.ctx, self.label)
        data_fp = hashlib.sha256(json.dumps(inputs, sort_keys=True).encode()).hexdigest()[:32]

        def work() -> UnitResult:
            from stages.train.loop import train

            # No pose label is read: the ground-truth column is dropped before the tables reach training.
            tables = [read_manifest(self.ctx.layout.frames(s), "frames").drop_columns(["gt_world_from_cam"])
                      for s in sequences]
            result = train(tables, out_dir, settings["train"], init=parent if parent is not None else RANDOM_INIT,
                           resume=True, restart_on_mismatch=True, label=self.label, data_fingerprint=data_fp,
                           init_seed=self.features.seed)
            path = write_manifest("checkpoints", [result.row], manifest,
                                  {"fingerprint": fp, "settings": json.dumps(to_plain(settings), sort_keys=True)})
            for stale in checkpoints_root(self.ctx, self.label).iterdir():
                if stale.is_dir() and stale.name != fp:
                    log.info("%s: removing the checkpoint of an earlier fine-tuning, %s", self.label, stale)
                    shutil.rmtree(stale, ignore_errors=True)
            loss = "n/a" if result.final_loss is None else f"{result.final_loss:.4f}"
            return UnitResult([out_dir, path], f"{result.steps} steps on {len(sequences)} sequences "
                                               f"(resumed at {result.resumed_from}), final loss {loss}")

        return Unit(self.name, ALL_SEQUENCES, fp, work, qualifier=self.label, params=self.params)

    def checkpoint_path(self) -> Path | None:
        """Where this step's tuned checkpoint is (or will be, once it ran); None when there is none to make."""
        if not self.learned:
            return None
        sequences = self.ctx.ingested_sequences()
        if not sequences:
            return None
        inputs, _, parent_sha = self._inputs(sequences)
        fp = fingerprint(self.name, {**self.settings(), "parent_sha256": parent_sha, "pass": self.pass_}, inputs)
        return checkpoints_root(self.ctx, self.label) / fp / "checkpoint.pt"


def finetune_step(ctx: RunContext, pass_: int = 0) -> Stage:
    """The finetune stage of the run's backend: the backbone (syncmatch) or the keypoint descriptor (rootsift)."""
    if ctx.config.estimate.features.backend == KEYPOINT_BACKEND:
        from .keypoint_finetune_step import KeypointFinetuneStep

        return KeypointFinetuneStep(ctx, pass_)
    return FinetuneStep(ctx, pass_)


def tuned_checkpoint_path(ctx: RunContext, pass_: int) -> Path | None:
    """The checkpoint the finetune step after pass ``pass_`` writes, i.e. the one pass ``pass_ + 1`` should use.

    Computed from the unit's fingerprint, so it is known before the step runs (dry runs) and changes with
    the parent checkpoint, the data and the settings. None when there is nothing to fine-tune (no ingested
    sequence; on the keypoint path: the stage is off or pass ``pass_`` has no poses yet).
    """
    return finetune_step(ctx, pass_).checkpoint_path()  # type: ignore[attr-defined]


def pass_context(ctx: RunContext, pass_: int) -> RunContext:
    """The context pass ``pass_`` (>= 1) runs in: a copy of the run's config whose features load the
    checkpoint the fine-tuning before it writes (the run's own config, saved to config.json, is untouched)."""
    import copy

    if pass_ < 1:
        return ctx
    before = pass_context(ctx, pass_ - 1)  # fine-tuning k starts from the checkpoint pass k used
    path = tuned_checkpoint_path(before, pass_ - 1)
    config = copy.deepcopy(before.config)
    if path is not None:
        config.estimate.features.checkpoint = str(path.resolve())
    return RunContext(config, download_errors=ctx.download_errors)
