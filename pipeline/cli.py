"""The ``syncpose`` command line: thin typer commands over the pipeline steps.

Exit codes: 0 all units succeeded, 1 some unit failed (after all others finished), 2 bad usage or input.
"""

from __future__ import annotations

import atexit
import enum
import logging
from pathlib import Path
from typing import Annotated, Optional

import typer

from manifests import ManifestError, read_manifest
from manifests.io import storage_error
from stages.common import InputError
from stages.export import ExportFormat
from stages.features.config import RANDOM_INIT
from stages.ingest import DownloadConfig, DownloadError, download_eth3d

from . import __version__
from .config import PRESETS, DatasetName, RunConfig, apply_setting
from .context import RunContext
from .executors import Executor, ExecutorKind, ExecutorUnavailable, make_executor
from .layout import RunLayout, safe_name
from .lock import RunDirBusy, RunDirLock
from .logs import setup_logging
from .output import print_result
from .chain import run_chain
from .runner import StageReport, remove_stale_temporaries, run_stage, unit_state
from .state import StateStore
from .status import status_table
from .steps import EvaluateStep, ExportStep, IngestStep
from .steps.baseline_step import BaselineStep
from .steps.report_step import ReportStep
from .steps.finetune_step import finetune_step, pass_context
from .train_cli import register as register_train
from .steps.estimate_steps import ESTIMATOR_STAGES, estimate_label, estimator_steps
from .steps.sources import pose_labels, resolve_source

log = logging.getLogger("syncpose.cli")

app = typer.Typer(
    name="syncpose",
    no_args_is_help=True,
    add_completion=False,
    help="Annotate RGB-D video datasets with camera poses (SyncMatch), resumably, in batch.",
)


class StageName(str, enum.Enum):
    """Stages of the annotate plan, in order."""

    ingest = "ingest"
    features = "features"
    match = "match"
    sync = "sync"
    refine = "refine"
    finetune = "finetune"
    export = "export"
    evaluate = "evaluate"
    report = "report"


class Method(str, enum.Enum):
    """Who estimates the poses: syncpose's own estimator stages, or a baseline in the same harness."""

    syncpose = "syncpose"
    colmap = "colmap"
    glomap = "glomap"
    open3d = "open3d"
    orbslam3 = "orbslam3"


class Backend(str, enum.Enum):
    rootsift = "rootsift"
    syncmatch = "syncmatch"


class ImageCheck(str, enum.Enum):
    header = "header"
    decode = "decode"
    none = "none"


class Source(str, enum.Enum):
    poses = "poses"
    gt = "gt"


DatasetOpt = Annotated[Optional[DatasetName], typer.Option("--dataset", "-d", help="Dataset preset.")]
RootOpt = Annotated[Optional[Path], typer.Option("--root", help="Folder holding the dataset's sequences (default: the preset's, e.g. data/eth3d).")]
RunDirOpt = Annotated[Optional[Path], typer.Option("--run-dir", help="Run directory for manifests, artifacts, logs and config (default: runs/<dataset>).")]
SequencesOpt = Annotated[Optional[str], typer.Option("--sequences", "-s", help="Comma-separated sequence names to restrict the run to.")]
ForceOpt = Annotated[bool, typer.Option("--force", help="Re-run units even when nothing changed.")]
DryRunOpt = Annotated[bool, typer.Option("--dry-run", help="Show what would run and what would be skipped; change nothing.")]
VerboseOpt = Annotated[bool, typer.Option("--verbose", "-v", help="Log debug messages too.")]
SeedOpt = Annotated[int, typer.Option("--seed", help="Seed for every random choice (same inputs and seed, same outputs).")]
VerifyOpt = Annotated[Optional[ImageCheck], typer.Option("--verify-images", help="How ingest checks images: 'header' reads each PNG's header and end (fast), 'decode' decodes every image, 'none' only checks they exist. Default: header, or the run's saved setting.")]
BaseUrlOpt = Annotated[Optional[str], typer.Option("--base-url", help="ETH3D SLAM base URL (for mirrors).")]
FormatOpt = Annotated[ExportFormat, typer.Option("--format", "-f", help="Export format.")]
SourceOpt = Annotated[Source, typer.Option("--source", help="Estimated poses of this run, or the dataset's ground truth.")]
BackendOpt = Annotated[Optional[Backend], typer.Option("--backend", help="Feature backend of the estimator (default: the run's saved setting, else rootsift).")]
SetOpt = Annotated[Optional[list[str]], typer.Option("--set", help="Override an estimator setting, e.g. --set match.candidates.window=6 --set refine.method=none, or an ingest one, e.g. --set ingest.depth_calibration.mode=auto (saved with the run).")]
CheckpointOpt = Annotated[Optional[str], typer.Option("--checkpoint", help="Backbone checkpoint for --backend syncmatch (default: the shipped checkpoints/syncmatch_synth_v1.pt; 'random' for a seeded random initialisation).")]
PosesOpt = Annotated[Optional[str], typer.Option("--poses", help="Poses label '<method>-pass<k>' (default: the newest in the run).")]
ExecutorOpt = Annotated[ExecutorKind, typer.Option("--executor", help="Where units run: 'local' (this machine; see --jobs) or 'ray' (a Ray cluster, or a local Ray instance; needs pip install syncpose[ray]).")]
JobsOpt = Annotated[int, typer.Option("--jobs", "-j", min=1, help="Units at a time: a local process pool of N workers (--executor local), or the CPUs of the local Ray instance (--executor ray; default all).")]
AutoJobsOpt = Annotated[Optional[int], typer.Option("--jobs", "-j", min=1, help="Units at a time. Default: every core, used by as many sequences as a stage has (a local process pool of min(cores, sequences) workers; a single sequence runs in this process and extracts its features in parallel chunks); --jobs 1: one unit at a time on one core; N: a pool of N workers. With --executor ray: the CPUs of the local Ray instance (default all).")]
RayAddressOpt = Annotated[Optional[str], typer.Option("--ray-address", help="Join this Ray cluster ('auto' or HOST:PORT) instead of starting a local instance; the run directory must be on a filesystem every node mounts at the same path.")]
RetriesOpt = Annotated[int, typer.Option("--retries", min=0, help="Times a unit is retried when its worker process dies (pool or Ray); a unit's own errors are not retried.")]


_executors: dict[tuple, Executor] = {}


def _executor(kind: ExecutorKind, jobs: int | None, ray_address: str | None, retries: int,
              light: bool = False) -> Executor:
    """The command's executor (one per command, made on first use, closed by _finish); ``light`` for the
    commands whose units need no torch (ingest, export, evaluate: see make_executor)."""
    key = (ExecutorKind(kind), jobs, ray_address, retries, light)
    if key not in _executors:
        try:
            _executors[key] = make_executor(*key)
        except (ExecutorUnavailable, ValueError) as exc:
            raise _fail(str(exc)) from exc
        log.info("executor: %s", _executors[key].describe())
    return _executors[key]


def _close_executors() -> None:
    while _executors:
        _executors.popitem()[1].close()


atexit.register(_close_executors)


def _split(names: str | None) -> list[str] | None:
    if not names:
        return None
    parts = [n.strip() for n in names.split(",") if n.strip()]
    return parts or None


def _fail(message: str) -> typer.Exit:
    log.error(message)
    return typer.Exit(2)


def _run_dir(dataset: DatasetName | None, run_dir: Path | None) -> Path:
    if run_dir is not None:
        return run_dir
    if dataset is not None:
        return Path("runs") / dataset.value
    raise _fail("pass --run-dir (or --dataset, for the default runs/<dataset>)")


def _new_config(dataset: DatasetName | None, root: Path | None, run_dir: Path | None, sequences: str | None,
                seed: int, base_url: str | None, verify_images: ImageCheck | None = None,
                force: bool = False) -> RunConfig:
    """The configuration for a command that ingests: from the options, then the run's saved config."""
    run_dir = _run_dir(dataset, run_dir)
    saved: RunConfig | None = None
    if RunLayout(run_dir).config.exists():
        try:
            saved = RunConfig.load(run_dir)
        except (OSError, ValueError) as exc:
            raise _fail(str(exc)) from exc
    if dataset is None:
        if saved is None:
            raise _fail(f"{run_dir}: no saved run configuration; pass --dataset")
        dataset = DatasetName(saved.dataset)
    if saved is not None and saved.dataset != dataset.value:
        raise _fail(f"{run_dir} holds a {saved.dataset!r} run; use another --run-dir for {dataset.value!r}")
    preset = PRESETS[dataset]
    if root is not None and saved is not None and str(root.resolve()) != saved.root and not force:
        raise _fail(f"{run_dir} was made from {saved.root}, not {root.resolve()}: use another --run-dir, "
                    "or --force to point this run at the new root (its old sequences are dropped)")
    if root is None:
        if saved is not None:
            root = Path(saved.root)
        elif preset.default_root is not None:
            root = Path(preset.default_root)
        else:
            raise _fail(f"the {dataset.value!r} preset has no default location: pass --root PATH")
    config = RunConfig(dataset=dataset.value, root=str(root.resolve()), run_dir=str(run_dir),
                       sequences=_split(sequences), seed=seed)
    if saved is not None:
        config.ingest, config.download, config.evaluate = saved.ingest, saved.download, saved.evaluate
        config.estimate, config.baselines = saved.estimate, saved.baselines
    if base_url:
        config.download.base_url = base_url
    if verify_images is not None:
        config.ingest.verify_images = verify_images.value
    return config


def _existing_config(dataset: DatasetName | None, run_dir: Path | None, sequences: str | None) -> RunConfig:
    run_dir = _run_dir(dataset, run_dir)
    try:
        config = RunConfig.load(run_dir)
    except (OSError, ValueError) as exc:
        raise _fail(str(exc)) from exc
    if dataset is not None and dataset.value != config.dataset:
        raise _fail(f"{run_dir} holds a {config.dataset!r} run, not {dataset.value!r}")
    config.sequences = _split(sequences)
    if config.sequences and config.layout.sequences.exists():
        try:
            rows = read_manifest(config.layout.sequences, "sequences").to_pylist()
        except ManifestError as exc:
            raise _fail(str(exc)) from exc
        known = {r["name"]: r for r in rows}
        unknown = [n for n in config.sequences if n not in known]
        if unknown:
            raise _fail(f"unknown sequence(s) {', '.join(unknown)} in {config.layout.sequences}; "
                        f"available: {', '.join(sorted(known))}")
        for name in config.sequences:
            if known[name]["status"] != "ok":
                log.warning("%s: its ingest failed (%s); nothing to do for it", name, known[name]["error"])
    return config


_held: list[RunDirLock] = []


def _release_lock() -> None:
    while _held:
        _held.pop().release()


def _hold_lock(run_dir: Path) -> None:
    """Lock the run directory until the command finishes (released by the OS if the process dies; a lock
    left by an earlier command of the same process, as in tests, is released first)."""
    _close_executors()
    _release_lock()
    lock = RunDirLock(run_dir)
    try:
        lock.acquire()
    except RunDirBusy as exc:
        raise _fail(str(exc)) from exc
    _held.append(lock)
    atexit.register(lock.release)


def _start(config: RunConfig, verbose: bool, command: str, dry_run: bool = False) -> RunContext:
    """Logging, the run-directory lock and clean-up of an interrupted run; a dry run touches nothing."""
    layout = config.layout
    if dry_run:
        setup_logging(verbose)
    else:
        try:
            layout.root.mkdir(parents=True, exist_ok=True)
            setup_logging(verbose, layout.logs)
            _hold_lock(layout.root)
            removed = remove_stale_temporaries(layout.root)
        except OSError as exc:  # a read-only or full run directory: say so, change nothing
            setup_logging(verbose)
            problem = storage_error(exc.filename or layout.root, exc)
            raise _fail(str(problem or f"{exc.filename or layout.root}: cannot use the run directory ({exc})")) from exc
        if removed:
            log.info("removed %d temporary files left by an interrupted run", removed)
    log.info("syncpose %s %s: dataset %s, root %s, run dir %s", __version__, command, config.dataset, config.root, layout.root)
    return RunContext(config)


def _warn_if_ingest_is_out_of_date(ctx: RunContext) -> None:
    """Export and evaluate read what ingest wrote: say so when the dataset changed since (they go on)."""
    try:
        units = IngestStep(ctx).plan()
        ingested = ctx.ingested_sequences()
    except (InputError, ManifestError, OSError) as exc:
        log.warning("cannot check whether the ingested data is up to date: %s", exc)
        return
    store = StateStore(ctx.layout)
    stale = sorted(u.sequence for u in units if unit_state(store, u) == "stale")
    gone = sorted(set(ingested) - {u.sequence for u in units})
    if stale:
        log.warning("the data of %s changed since it was ingested; run `syncpose ingest` to refresh it", ", ".join(stale))
    if gone:
        log.warning("%s no longer in %s; run `syncpose ingest` to drop it", ", ".join(gone), ctx.config.root)


def _finish(reports: list[StageReport]) -> None:
    _close_executors()
    _release_lock()
    failed = {unit: err for r in reports for unit, err in r.failed.items()}
    for report in reports:
        log.info("summary: %s", report.line())
    if failed:
        log.error("%d unit(s) failed:", len(failed))
        for unit, err in failed.items():
            log.error("  %s: %s", unit, err)
        raise typer.Exit(1)


def _guard(fn, *args, **kwargs):  # noqa: ANN001, ANN202 - tiny adapter turning input errors into exit 2
    try:
        return fn(*args, **kwargs)
    except (InputError, ManifestError, DownloadError, FileNotFoundError, ExecutorUnavailable) as exc:
        raise _fail(str(exc)) from exc


@app.command()
def ingest(
    dataset: DatasetOpt = None, root: RootOpt = None, run_dir: RunDirOpt = None, sequences: SequencesOpt = None,
    force: ForceOpt = False, dry_run: DryRunOpt = False, seed: SeedOpt = 0, base_url: BaseUrlOpt = None,
    verify_images: VerifyOpt = None, verbose: VerboseOpt = False, executor: ExecutorOpt = ExecutorKind.local,
    jobs: JobsOpt = 1, ray_address: RayAddressOpt = None, retries: RetriesOpt = 3,
) -> None:
    """Read every sequence (downloading ETH3D or rendering the demo when missing) into manifests."""
    config = _new_config(dataset, root, run_dir, sequences, seed, base_url, verify_images, force)
    ctx = _start(config, verbose, "ingest", dry_run)
    _finish([_guard(run_stage, IngestStep(ctx, force=force), ctx.layout, force=force, dry_run=dry_run,
                    on_planned=config.save, executor=_executor(executor, jobs, ray_address, retries, light=True))])


@app.command()
def export(
    run_dir: RunDirOpt = None, format: FormatOpt = ExportFormat.TUM, source: SourceOpt = Source.poses,
    poses: PosesOpt = None, out: Annotated[Optional[Path], typer.Option("--out", help="Output folder (default: <run-dir>/exports/<gt or poses label>/<format>).")] = None,
    dataset: DatasetOpt = None, sequences: SequencesOpt = None, force: ForceOpt = False, dry_run: DryRunOpt = False,
    verbose: VerboseOpt = False, executor: ExecutorOpt = ExecutorKind.local, jobs: JobsOpt = 1,
    ray_address: RayAddressOpt = None, retries: RetriesOpt = 3,
    voxel: Annotated[Optional[float], typer.Option("--voxel", help="Voxel size in metres of --format mesh (TSDF fusion; default 0.01).")] = None,
) -> None:
    """Write poses as TUM (ETH3D submission), COLMAP, nerfstudio or ScanNet files, a fused mesh or a Rerun recording."""
    if out is not None and out.exists() and not out.is_dir():
        raise _fail(f"{out}: --out is a file; pass a folder")
    setup_logging(verbose)  # the checks below log their errors
    if voxel is not None and format is not ExportFormat.MESH:
        raise _fail(f"--voxel is a setting of --format mesh, not of --format {format.value}")
    if voxel is not None and not voxel > 0:
        raise _fail(f"--voxel {voxel}: the mesh voxel size must be > 0 metres (e.g. 0.01)")
    if format is ExportFormat.RERUN:
        from stages.export.rerun_export import RerunUnavailable, require_rerun

        try:
            require_rerun()
        except RerunUnavailable as exc:
            raise _fail(str(exc)) from exc
    config = _existing_config(dataset, run_dir, sequences)
    ctx = _start(config, verbose, "export", dry_run)
    _warn_if_ingest_is_out_of_date(ctx)
    pose_source = _guard(resolve_source, ctx, source.value, poses)
    step = ExportStep(ctx, format, pose_source, out, voxel=voxel)
    report = _guard(run_stage, step, ctx.layout, force=force, dry_run=dry_run,
                    executor=_executor(executor, jobs, ray_address, retries, light=True))
    if not dry_run:
        log.info("exported to %s", step.out_dir)
    _finish([report])


@app.command()
def evaluate(
    run_dir: RunDirOpt = None,
    trajectory: Annotated[Optional[Path], typer.Option("--trajectory", "-t", help="A TUM trajectory file (any tool's), or a folder of <sequence>.txt files.")] = None,
    sequence: Annotated[Optional[str], typer.Option("--sequence", help="Sequence a single --trajectory file belongs to (default: its file name, or the run's only sequence).")] = None,
    label: Annotated[Optional[str], typer.Option("--label", help="Name for this estimate in reports (default: the poses label, or file-<trajectory file or folder name>).")] = None,
    source: SourceOpt = Source.poses, poses: PosesOpt = None, dataset: DatasetOpt = None, sequences: SequencesOpt = None,
    force: ForceOpt = False, dry_run: DryRunOpt = False, verbose: VerboseOpt = False,
    executor: ExecutorOpt = ExecutorKind.local, jobs: JobsOpt = 1, ray_address: RayAddressOpt = None,
    retries: RetriesOpt = 3,
) -> None:
    """Score estimates by ETH3D's rules (ATE RMSE after SE(3)/Sim(3) alignment, RPE, success, AUC)."""
    config = _existing_config(dataset, run_dir, sequences)
    ctx = _start(config, verbose, "evaluate", dry_run)
    _warn_if_ingest_is_out_of_date(ctx)
    if trajectory is not None:
        files = _guard(_trajectory_files, ctx, trajectory, sequence)
        step = EvaluateStep(ctx, trajectories=files, label=label or f"file-{trajectory.stem}",
                            whole_dataset=trajectory.is_dir())
    else:
        step = EvaluateStep(ctx, source=_guard(resolve_source, ctx, source.value, poses), label=label)
    _finish([_guard(run_stage, step, ctx.layout, force=force, dry_run=dry_run,
                    executor=_executor(executor, jobs, ray_address, retries, light=True))])


def _trajectory_files(ctx: RunContext, trajectory: Path, sequence: str | None) -> dict[str, Path | None]:
    if not trajectory.exists():
        raise InputError(trajectory, "no such trajectory file or folder")
    names = ctx.ingested_sequences()
    if trajectory.is_dir():
        candidates = sorted(p for p in trajectory.glob("*.txt") if not p.stem.endswith("_runtime"))
        unmatched = [p.name for p in candidates if p.stem not in names]
        if unmatched:
            log.warning("%s: %s match no ingested sequence; ignored", trajectory, ", ".join(unmatched))
        files: dict[str, Path | None] = {p.stem: p for p in candidates if p.stem in names}
        if not files:
            raise InputError(trajectory, f"no <sequence>.txt file for any ingested sequence ({', '.join(names)})")
        missing = [n for n in names if n not in files]
        if missing:
            log.warning("%s: no trajectory for %s; evaluated as failures", trajectory, ", ".join(missing))
        return {n: files.get(n) for n in names}
    if sequence is not None and sequence not in names:
        raise InputError(trajectory, f"--sequence {sequence!r} is not an ingested sequence of this run "
                         f"({', '.join(names)})")
    if sequence is None:
        if trajectory.stem in names:
            sequence = trajectory.stem
        elif len(names) == 1:
            sequence = names[0]
        else:
            raise InputError(trajectory, f"cannot tell which sequence this is; pass --sequence (one of {', '.join(names)})")
    return {sequence: trajectory}


@app.command()
def report(
    run_dir: RunDirOpt = None, poses: PosesOpt = None,
    out: Annotated[Optional[Path], typer.Option("--out", help="HTML file to write (default: <run-dir>/report.html).")] = None,
    dataset: DatasetOpt = None, sequences: SequencesOpt = None, force: ForceOpt = False, dry_run: DryRunOpt = False,
    verbose: VerboseOpt = False,
) -> None:
    """Write one self-contained HTML page of the run: summary, sortable sequence table, per-sequence pictures."""
    if out is not None and out.is_dir():
        raise _fail(f"{out}: --out is a folder; pass an .html file name")
    config = _existing_config(dataset, run_dir, sequences)
    ctx = _start(config, verbose, "report", dry_run)
    if not ctx.ingested_sequences():
        raise _fail(f"{ctx.layout.sequences}: no ingested sequence in this run directory; run `syncpose ingest` first")
    pose_source = _guard(resolve_source, ctx, Source.poses.value, poses)
    step = ReportStep(ctx, pose_source, out)
    result = _guard(run_stage, step, ctx.layout, force=force, dry_run=dry_run)
    if step.path is not None:
        log.info("open %s", step.path.as_uri())
    _finish([result])


@app.command()
def status(run_dir: RunDirOpt = None, dataset: DatasetOpt = None, verbose: VerboseOpt = False) -> None:
    """Print a stage x sequence table: done / stale / failed (with reason) / pending."""
    config = _existing_config(dataset, run_dir, None)
    setup_logging(verbose)
    print_result(status_table(RunContext(config)))


def _apply_estimator_options(config: RunConfig, backend: Backend | None, checkpoint: str | None,
                             settings: list[str] | None = None) -> None:
    for item in settings or []:
        try:
            # ingest.* reaches the ingest settings (e.g. ingest.depth_calibration.mode=auto); all else the estimator's
            apply_setting(config if item.startswith("ingest.") else config.estimate, item)
        except ValueError as exc:
            raise _fail(f"--set {item}: {exc}") from exc
    if backend is not None:
        config.estimate.features.backend = backend.value
    if checkpoint == RANDOM_INIT:
        config.estimate.features.checkpoint = RANDOM_INIT
    elif checkpoint is not None:
        if not Path(checkpoint).is_file():
            raise _fail(f"{checkpoint}: --checkpoint is not a file (or pass 'random')")
        config.estimate.features.checkpoint = str(Path(checkpoint).resolve())


def _estimate(ctx: RunContext, chosen: list[str], force: bool, dry_run: bool, pass_: int = 0,
              executor: Executor | None = None) -> list[StageReport]:
    """Run the chosen estimator stages of one pass, chained per sequence (a sequence's match starts when its
    own features are done); a dry run plans stage by stage."""
    steps = [step for step in estimator_steps(ctx, pass_) if step.name in chosen]
    if len(steps) > 1 and not dry_run:
        return _guard(run_chain, steps, ctx.layout, force=force, executor=executor)
    return [_guard(run_stage, step, ctx.layout, force=force, dry_run=dry_run, executor=executor) for step in steps]


@app.command()
def annotate(
    dataset: DatasetOpt = DatasetName.demo, root: RootOpt = None, run_dir: RunDirOpt = None,
    sequences: SequencesOpt = None,
    from_stage: Annotated[StageName, typer.Option("--from", help="First stage to run.")] = StageName.ingest,
    until_stage: Annotated[StageName, typer.Option("--until", help="Last stage to run.")] = StageName.report,
    formats: Annotated[str, typer.Option("--formats", help="Comma-separated export formats (mesh: TSDF-fused PLY + preview; rerun: .rrd, needs rerun-sdk).")] = "tum,colmap,nerfstudio,scannet,mesh",
    backend: BackendOpt = None, checkpoint: CheckpointOpt = None, settings: SetOpt = None,
    method: Annotated[Method, typer.Option("--method", help="syncpose (the estimator stages) or a baseline: colmap, glomap, open3d, orbslam3 (needs pip install syncpose[orbslam3]).")] = Method.syncpose,
    orb_vocabulary: Annotated[Optional[Path], typer.Option("--orb-vocabulary", help="ORBvoc.txt for --method orbslam3 (default: one built from the dataset's own frames).")] = None,
    no_finetune: Annotated[bool, typer.Option("--no-finetune", help="Skip fine-tuning (the keypoint descriptor, or the backbone with --backend syncmatch) and pass 1.")] = False,
    force: ForceOpt = False, dry_run: DryRunOpt = False, seed: SeedOpt = 0, base_url: BaseUrlOpt = None,
    verify_images: VerifyOpt = None, verbose: VerboseOpt = False, executor: ExecutorOpt = ExecutorKind.local,
    jobs: AutoJobsOpt = None, ray_address: RayAddressOpt = None, retries: RetriesOpt = 3,
) -> None:
    """Run the whole plan for a dataset: ingest, features, match, sync, refine, export, evaluate, report."""
    order = list(StageName)
    chosen = [s.value for s in order[order.index(from_stage): order.index(until_stage) + 1]]
    if not chosen:
        raise _fail(f"--from {from_stage.value} comes after --until {until_stage.value}")
    try:
        export_formats = [ExportFormat(f.strip()) for f in formats.split(",") if f.strip()]
    except ValueError as exc:
        raise _fail(f"--formats: {exc}") from exc
    config = _new_config(dataset, root, run_dir, sequences, seed, base_url, verify_images, force)
    _apply_estimator_options(config, backend, checkpoint, settings)
    ctx = _start(config, verbose, "annotate", dry_run)
    reports: list[StageReport] = []
    if StageName.ingest.value in chosen:
        reports.append(_guard(run_stage, IngestStep(ctx, force=force), ctx.layout, force=force, dry_run=dry_run,
                              on_planned=config.save, executor=_executor(executor, jobs, ray_address, retries)))
    elif not dry_run:
        config.save()
    run_labels: list[str] = []
    if method is Method.syncpose:
        units_on = _executor(executor, jobs, ray_address, retries)
        reports.extend(_estimate(ctx, chosen, force, dry_run, executor=units_on))
        backend_name = config.estimate.features.backend
        run_labels = [estimate_label(backend_name, 0)]
        learned = backend_name == Backend.syncmatch.value
        if not no_finetune and (learned or config.estimate.keypoint_finetune.enabled):
            # Pass 0 -> fine-tune the features (learned: the backbone; rootsift: the keypoint descriptor) on
            # this dataset's own videos (no labels) -> pass 1.
            if "finetune" in chosen:
                reports.append(_guard(run_stage, finetune_step(ctx, 0), ctx.layout, force=force, dry_run=dry_run))
            try:
                ctx1 = pass_context(ctx, 1)
            except InputError as exc:
                log.error("Skipping pass 1: %s", exc)
                ctx1 = None
            tuned = None if ctx1 is None else ctx1.config.estimate.features.checkpoint
            if not learned and not dry_run and tuned is not None and Path(tuned).is_file() and _kept_rootsift(tuned):
                log.info("Skipping pass 1: the fine-tuning kept plain RootSIFT (it matched best on its validation pairs)")
                ctx1 = None
            if ctx1 is not None and ((dry_run and (learned or tuned is not None)) or Path(str(tuned)).is_file()):
                reports.extend(_estimate(ctx1, chosen, force, dry_run, pass_=1, executor=units_on))
                run_labels.append(estimate_label(backend_name, 1))
        label = run_labels[-1]
    else:
        if orb_vocabulary is not None:
            config.baselines.orbslam3.vocabulary = str(orb_vocabulary.resolve())
        step = BaselineStep(ctx, method.value, config.baselines)
        if step.unavailable:
            raise _fail(f"--method {method.value}: {step.unavailable}")
        if any(s in chosen for s in ESTIMATOR_STAGES):
            reports.append(_guard(run_stage, step, ctx.layout, force=force, dry_run=dry_run,
                                  executor=_executor(executor, jobs, ray_address, retries)))
        label = step.label
        run_labels = [label]
    present = pose_labels(ctx)
    labels = [name for name in run_labels if name in present]
    if label not in present and any(s in chosen for s in ("export", "evaluate", "report")):
        log.info("Skipping export, evaluate and report: no %s poses in %s", label, ctx.layout.manifests / "poses")
    for name in labels:
        pose_source = resolve_source(ctx, Source.poses.value, name)
        if "export" in chosen and name == label:  # the last pass is exported; every pass is evaluated
            for fmt in export_formats:
                reports.append(_guard(run_stage, ExportStep(ctx, fmt, pose_source, skip_unfusable=True), ctx.layout,
                                      force=force, dry_run=dry_run,
                                      executor=_executor(executor, jobs, ray_address, retries)))
        if "evaluate" in chosen:
            reports.append(_guard(run_stage, EvaluateStep(ctx, source=pose_source), ctx.layout, force=force, dry_run=dry_run,
                                  executor=_executor(executor, jobs, ray_address, retries)))
    if "report" in chosen and label in present:  # last: it shows what the steps above wrote
        reports.append(_guard(run_stage, ReportStep(ctx, resolve_source(ctx, Source.poses.value, label)), ctx.layout,
                              force=force, dry_run=dry_run))
    if not dry_run:
        _print_quality(ctx, labels)
    _finish(reports)


def _kept_rootsift(checkpoint: str) -> bool:
    """Whether a keypoint-descriptor checkpoint is the untrained model (pass 1 would repeat pass 0)."""
    from stages.train.keypoint_descriptor import is_identity, load_descriptor_checkpoint

    try:
        return is_identity(load_descriptor_checkpoint(checkpoint)[0])
    except InputError:
        return False  # pass 1's features unit reports the broken file


def _print_quality(ctx: RunContext, labels: list[str]) -> None:
    """One line per sequence: the estimator's own verdict (no ground truth used)."""
    for label in labels:
        for sequence in ctx.ingested_sequences():
            path = ctx.layout.quality(label, sequence)
            if not path.exists():
                continue
            row = read_manifest(path, "quality").to_pylist()[0]
            verdict = f"LIKELY FAILED ({row['reason']})" if row["likely_failed"] else "looks ok"
            source = row.get("poses_from_pass")
            kept = f", poses of pass {source}" if source is not None and source != row["pass"] else ""
            log.info("quality %s %s: %s; %d/%d frames registered, %d loops, refinement %s%s, %.1f s",
                     label, sequence, verdict, row["num_frames"] - row["frames_interpolated"], row["num_frames"],
                     row["loops_accepted"], row["refinement"], kept, row["runtime_s"] or 0.0)


def _stage_command(stage: str):  # noqa: ANN202 - builds one typer command per estimator stage
    def command(
        dataset: DatasetOpt = None, run_dir: RunDirOpt = None, sequences: SequencesOpt = None,
        backend: BackendOpt = None, checkpoint: CheckpointOpt = None, settings: SetOpt = None,
        force: ForceOpt = False, dry_run: DryRunOpt = False, verbose: VerboseOpt = False,
        executor: ExecutorOpt = ExecutorKind.local, jobs: JobsOpt = 1, ray_address: RayAddressOpt = None,
        retries: RetriesOpt = 3,
    ) -> None:
        config = _existing_config(dataset, run_dir, sequences)
        _apply_estimator_options(config, backend, checkpoint, settings)
        ctx = _start(config, verbose, stage, dry_run)
        if not dry_run:
            config.save()
        _finish(_estimate(ctx, [stage], force, dry_run, executor=_executor(executor, jobs, ray_address, retries)))

    command.__doc__ = {
        "features": "Detect, describe and lift keypoints of every frame (rootsift or syncmatch backend).",
        "match": "Register candidate pairs (window, all pairs for short sequences, retrieval loops).",
        "sync": "Robust global synchronization, pose-based loop closures, GART re-matching, poses for every frame.",
        "refine": "Bundle adjustment with a depth prior and dense odometry factors, kept unless held-aside matches disagree.",
    }[stage]
    return command


for _stage in ESTIMATOR_STAGES:
    app.command(name=_stage)(_stage_command(_stage))
register_train(app)


@app.command()
def synth(
    out: Annotated[Optional[Path], typer.Option("--out", help="Folder to write the sequences into (ETH3D SLAM layout).")] = None,
    suite: Annotated[bool, typer.Option("--suite", help="Write the difficulty suite: sequences per family, named by family.")] = False,
    family: Annotated[str, typer.Option("--family", help="Family for a non-suite set (see --list-families).")] = "easy",
    count: Annotated[int, typer.Option("--count", min=1, help="Number of sequences (non-suite), or per family with --suite.")] = 1,
    frames: Annotated[Optional[int], typer.Option("--frames", min=2, help="Frames per sequence (default: the family's).")] = None,
    width: Annotated[Optional[int], typer.Option("--width", min=16, help="Image width (default 640).")] = None,
    height: Annotated[Optional[int], typer.Option("--height", min=16, help="Image height (default 480).")] = None,
    fps: Annotated[Optional[float], typer.Option("--fps", min=1.0, help="Frame rate (default: the family's).")] = None,
    seed: SeedOpt = 0,
    prefix: Annotated[Optional[str], typer.Option("--prefix", help="Name prefix for a non-suite set (default: the family).")] = None,
    list_families: Annotated[bool, typer.Option("--list-families", help="Print the families and exit.")] = False,
    force: Annotated[bool, typer.Option("--force", help="Re-render sequences that exist with other settings.")] = False,
    verbose: VerboseOpt = False,
) -> None:
    """Render synthetic RGB-D sequences with exact ground truth (the demo data and the difficulty suite)."""
    from stages.synth import BASE_FAMILIES, FAMILIES, SynthOutputError, family_config, is_family, write_sequences, write_suite

    if list_families:
        extra = [f"real_{f}" for f in BASE_FAMILIES if f"real_{f}" not in FAMILIES]
        typer.echo("\n".join(FAMILIES))
        typer.echo("also (not in --suite): " + ", ".join(extra))
        return
    if out is None:
        raise _fail("pass --out DIR")
    if out.exists() and not out.is_dir():
        raise _fail(f"{out}: --out is a file; pass a folder")
    if prefix is not None:
        try:
            safe_name(prefix)
        except ValueError as exc:
            raise _fail(f"--prefix: {exc}; it names sequence folders inside --out") from exc
    setup_logging(verbose, out / ".logs")
    if suite and (family != "easy" or prefix is not None):
        raise _fail("--family and --prefix make a non-suite set; --suite writes every family with its own name")
    if not suite and not is_family(family):
        raise _fail(f"--family {family!r}: unknown; choose from {', '.join(FAMILIES)} or real_<family> (see --list-families)")
    try:
        if suite:
            paths = write_suite(out, seed=seed, per_family=count, num_frames=frames, width=width, height=height,
                                fps=fps, overwrite=force)
        else:
            config = family_config(family, num_frames=frames, width=width, height=height, fps=fps)
            paths = write_sequences(out, count, config, seed=seed, prefix=prefix or family, overwrite=force)
    except (SynthOutputError, ValueError) as exc:
        raise _fail(str(exc)) from exc
    log.info("synth: %d sequences in %s", len(paths), out)


@app.command()
def download(
    root: Annotated[Path, typer.Option("--root", help="Folder to download ETH3D SLAM into.")] = Path("data/eth3d"),
    sequences: SequencesOpt = None, base_url: BaseUrlOpt = None, verbose: VerboseOpt = False,
) -> None:
    """Download ETH3D SLAM sequences (resumable; verified; skips finished ones)."""
    setup_logging(verbose, root / ".logs")
    conf = DownloadConfig() if base_url is None else DownloadConfig(base_url=base_url)
    results = _guard(download_eth3d, root, _split(sequences), conf)
    failed = [r for r in results if not r.ok]
    log.info("download: %d sequences ok, %d failed", len(results) - len(failed), len(failed))
    for r in failed:
        log.error("  %s: %s", r.name, r.error)
    if failed:
        raise typer.Exit(1)


@app.callback()
def main() -> None:
    """syncpose: camera poses for RGB-D video datasets."""


if __name__ == "__main__":  # pragma: no cover
    app()
