"""Run the finetune stage of an existing run directory (forced), for the kill tests' subprocess."""

from __future__ import annotations

import sys
from pathlib import Path

from pipeline.config import RunConfig
from pipeline.context import RunContext
from pipeline.runner import StageReport, run_stage
from pipeline.steps.finetune_step import finetune_step


def finetune_again(run_dir: Path) -> StageReport:
    ctx = RunContext(RunConfig.load(run_dir))
    return run_stage(finetune_step(ctx, 0), ctx.layout, force=True)


if __name__ == "__main__":
    finetune_again(Path(sys.argv[1]))
