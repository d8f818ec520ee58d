"""``syncpose train``: ingest a dataset into a scratch run directory, then train the backbone on it.

Registered on the main typer app by :func:`register` (``pipeline.cli`` calls it). Thin: the work is
``pipeline.steps.IngestStep`` and ``stages.train.train``.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path
from typing import Annotated, Optional

import typer

from manifests import ManifestError, read_manifest, write_manifest
from stages.common import InputError

from .config import DatasetName, RunConfig
from .context import RunContext
from .lock import RunDirBusy, RunDirLock
from .logs import setup_logging
from .runner import remove_stale_temporaries, run_stage
from .steps import IngestStep

log = logging.getLogger("syncpose.cli")

#: Inside ``--out``: the scratch run directory holding the ingested manifests of ``--data``.
SCRATCH_RUN = "data"


def parse_resolution(text: str) -> tuple[int, int]:
    """``"120x160"`` (height x width) -> (120, 160)."""
    match = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not match:
        raise typer.BadParameter(f"{text!r}: expected HEIGHTxWIDTH, e.g. 120x160")
    return int(match.group(1)), int(match.group(2))


def parse_spacing(text: str) -> tuple[int, int]:
    """``"1-8"`` (a range) or ``"3"`` (fixed) -> (min, max) frames between consecutive views."""
    match = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", text)
    if not match:
        raise typer.BadParameter(f"{text!r}: expected MIN-MAX or N, e.g. 1-8")
    low = int(match.group(1))
    return low, int(match.group(2) or low)


def _exit(message: str, code: int = 2) -> typer.Exit:
    log.error(message)
    return typer.Exit(code)


def train_command(
    data: Annotated[Path, typer.Option("--data", help="Dataset folder: sequences in ETH3D SLAM or TUM layout (or where --dataset demo renders its sequences).")],
    out: Annotated[Path, typer.Option("--out", help="Checkpoint folder: checkpoint.pt, state.pt (resume), history/evaluation Parquet, curves.png, checkpoints.parquet.")],
    dataset: Annotated[DatasetName, typer.Option("--dataset", "-d", help="How --data is read (ingest presets).")] = DatasetName.folder,
    steps: Annotated[int, typer.Option("--steps", min=1, help="Optimizer steps.")] = 300,
    resolution: Annotated[str, typer.Option("--resolution", help="Training resolution HEIGHTxWIDTH (multiples of 4).")] = "120x160",
    views: Annotated[int, typer.Option("--views", min=2, help="Frames per clip (the paper's best: 5).")] = 5,
    batch: Annotated[int, typer.Option("--batch", min=1, help="Clips per optimizer step.")] = 2,
    spacing: Annotated[str, typer.Option("--spacing", help="Frames between consecutive views: MIN-MAX (drawn per clip) or N.")] = "1-8",
    lr: Annotated[float, typer.Option("--lr", help="AdamW learning rate (after warm-up; cosine decay).")] = 1e-3,
    checkpoint_every: Annotated[int, typer.Option("--checkpoint-every", min=1, help="Steps between resumable checkpoints.")] = 25,
    eval_every: Annotated[int, typer.Option("--eval-every", min=1, help="Steps between evaluations on held-aside clips.")] = 50,
    eval_clips: Annotated[int, typer.Option("--eval-clips", min=0, help="Held-aside clips scored at each evaluation.")] = 8,
    resume: Annotated[bool, typer.Option("--resume/--no-resume", help="Continue from --out/state.pt when it is there (default), or start over.")] = True,
    init: Annotated[Optional[Path], typer.Option("--init", help="Backbone checkpoint to start from (default: seeded random initialisation).")] = None,
    half: Annotated[bool, typer.Option("--half", help="Also write checkpoint_fp16.pt (float16 weights, half the size).")] = False,
    sequences: Annotated[Optional[str], typer.Option("--sequences", "-s", help="Comma-separated sequence names to train on.")] = None,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the initialisation, the clips and WP-RANSAC.")] = 0,
    device: Annotated[str, typer.Option("--device", help="auto (CUDA when present), cpu or cuda.")] = "auto",
    threads: Annotated[Optional[int], typer.Option("--threads", min=1, help="torch CPU threads (default: torch's choice).")] = None,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log debug messages too.")] = False,
) -> None:
    """Train the SyncMatch backbone self-supervised (no pose labels) on a dataset's RGB-D video; resumable."""
    from stages.train import TrainConfig, TrainStateError, export_half, train
    from syncmatch import CheckpointError

    if out.exists() and not out.is_dir():
        raise _exit(f"{out}: --out is a file; pass a folder")
    if not data.exists() and dataset is not DatasetName.demo and dataset is not DatasetName.eth3d:
        raise _exit(f"{data}: --data does not exist")
    if init is not None and not init.is_file():
        raise _exit(f"{init}: --init is not a file")
    try:
        config = TrainConfig(steps=steps, resolution=parse_resolution(resolution), views=views, batch=batch,
                             spacing=parse_spacing(spacing), lr=lr, checkpoint_every=checkpoint_every,
                             eval_every=eval_every, eval_clips=eval_clips, seed=seed, device=device, threads=threads)
    except (ValueError, typer.BadParameter) as exc:
        raise _exit(str(exc)) from exc
    out.mkdir(parents=True, exist_ok=True)
    setup_logging(verbose, out / "logs")
    lock = RunDirLock(out)
    try:
        lock.acquire()
    except RunDirBusy as exc:
        raise _exit(str(exc)) from exc
    try:
        removed = remove_stale_temporaries(out)
        if removed:
            log.info("removed %d temporary files left by an interrupted run", removed)
        names = [n.strip() for n in sequences.split(",") if n.strip()] if sequences else None
        run = RunConfig(dataset=dataset.value, root=str(data.resolve()), run_dir=str(out / SCRATCH_RUN),
                        sequences=names, seed=seed)
        ctx = RunContext(run)
        try:
            report = run_stage(IngestStep(ctx), run.layout, on_planned=run.save)
            names = ctx.ingested_sequences()
            if not names:
                raise _exit(f"{data}: no sequence could be ingested ({len(report.failed)} failed); see the log")
            tables = [read_manifest(run.layout.frames(n), "frames") for n in names]
            result = train(tables, out, config, init, resume=resume, label="train")
            write_manifest("checkpoints", [result.row], out / "checkpoints.parquet",
                           {"fingerprint": result.row["sha256"][:32]})
            if half:
                export_half(result.checkpoint, out / "checkpoint_fp16.pt")
        except (InputError, ManifestError, CheckpointError, TrainStateError, ValueError) as exc:
            raise _exit(str(exc)) from exc
    finally:
        lock.release()
    log.info("train: checkpoint %s (%d steps, final loss %s); curves %s", result.checkpoint, result.steps,
             "n/a" if result.final_loss is None else f"{result.final_loss:.4f}", result.plot)
    if report.failed:
        log.error("%d sequence(s) could not be ingested and were left out:", len(report.failed))
        for unit, error in report.failed.items():
            log.error("  %s: %s", unit, error)
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    """Add the ``train`` command to the ``syncpose`` app."""
    app.command(name="train")(train_command)


if __name__ == "__main__":  # pragma: no cover - `python -m pipeline.train_cli train ...` before it is wired in
    _app = typer.Typer(no_args_is_help=True, add_completion=False)
    register(_app)

    @_app.callback()
    def _main() -> None:
        """syncpose training commands."""

    _app()
