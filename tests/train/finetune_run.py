"""A tiny run directory with the syncmatch backend and a few-step fine-tuning (shared with a subprocess)."""

from __future__ import annotations

import sys
from pathlib import Path

from pipeline.config import RunConfig
from pipeline.context import RunContext
from pipeline.runner import StageReport, run_stage
from pipeline.steps import IngestStep
from pipeline.steps.finetune_step import FinetuneStep
from stages.train import FinetuneConfig


def tiny_context(root: Path, run_dir: Path, steps: int = 2) -> RunContext:
    config = RunConfig(dataset="folder", root=str(root), run_dir=str(run_dir))
    config.estimate.features.backend = "syncmatch"
    config.estimate.features.checkpoint = "random"
    # Until pipeline/config.py carries `finetune`, the step reads it from this attribute, as it will then.
    config.estimate.finetune = FinetuneConfig(steps=steps, cuda_steps=steps, resolution=(48, 64), views=3,
                                              spacing=(1, 2), batch=1, warmup_steps=1, checkpoint_every=1,
                                              eval_clips=1, holdout_fraction=0.4, device="cpu")
    return RunContext(config)


def ingest_and_finetune(root: Path, run_dir: Path, steps: int = 2) -> tuple[RunContext, StageReport]:
    ctx = tiny_context(root, run_dir, steps)
    run_stage(IngestStep(ctx), ctx.layout)
    return ctx, run_stage(FinetuneStep(ctx, 0), ctx.layout)


if __name__ == "__main__":
    import torch

    torch.set_num_threads(1)
    ingest_and_finetune(Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3]))
