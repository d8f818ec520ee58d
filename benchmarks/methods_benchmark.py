"""Methods side by side, judged the way ETH3D judges SLAM systems: how many sequences each gets right.

Runs every given method on every ingested sequence of a run directory -- each baseline through
``BaselineStep`` (its own process per sequence, a time limit, failures recorded), then ``EvaluateStep``
-- so it resumes per method and sequence like every stage: a rerun only does what is missing or changed.
``syncpose`` is not run here: it is read from the run's poses (label ``syncpose-pass0``, else the newest
``syncmatch-pass*`` / ``rootsift-pass*``), written by ``syncpose annotate``.

Writes (default ``<run-dir>/reports/methods/``):
  methods.parquet         per sequence and method: SE(3)/Sim(3) ATE, rotation error, trivial reference,
                          success, frames posed, runtime, failure reason
  methods_totals.parquet  per method: success count, AUC at 2 and 8 cm, total runtime, frames per second
  methods.md              both tables, the methods skipped (with the install command), the plot
  methods_cumulative.png  fraction of sequences below each SE(3) ATE, one line per method

Usage: python benchmarks/methods_benchmark.py --run-dir runs/demo [--methods syncpose,colmap,glomap,orbslam3,open3d]
       [--executor local|ray] [--jobs N]
       [--time-limit 3600] [--threads N] [--orb-vocabulary ORBvoc.txt] [--out DIR] [--force]
"""

from __future__ import annotations

import argparse
import io
import json
import logging
import os
import platform
import sys
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from manifests import atomic_open, atomic_write_bytes, atomic_write_text, read_manifest, read_metadata  # noqa: E402
from pipeline.config import RunConfig  # noqa: E402
from pipeline.context import RunContext  # noqa: E402
from pipeline.lock import RunDirBusy, RunDirLock  # noqa: E402
from pipeline.logs import setup_logging  # noqa: E402
from pipeline.executors import Executor, ExecutorKind, ExecutorUnavailable, make_executor  # noqa: E402
from pipeline.runner import run_stage  # noqa: E402
from pipeline.steps import BaselineStep, EvaluateStep  # noqa: E402
from pipeline.steps.baseline_step import read_run_record  # noqa: E402
from pipeline.steps.sources import PoseSource, pose_labels  # noqa: E402
from stages.baselines import METHODS, BaselineConfig  # noqa: E402

log = logging.getLogger("syncpose.benchmark")

DEFAULT_METHODS = ("syncpose", "colmap", "glomap", "orbslam3", "open3d")
SYNCPOSE = "syncpose"
AUC_THRESHOLDS_CM = (2.0, 8.0)
CURVE_MAX_CM = 10.0

ROWS_SCHEMA = pa.schema([
    pa.field("sequence", pa.string(), nullable=False),
    pa.field("method", pa.string(), nullable=False),
    pa.field("label", pa.string(), nullable=False),  # poses label the method's result is read from
    pa.field("num_frames", pa.int32()),  # frames with ground truth
    pa.field("num_posed", pa.int32()),  # frames the method posed
    pa.field("ate_se3_cm", pa.float64()),
    pa.field("ate_sim3_cm", pa.float64()),
    pa.field("rot_err_mean_deg", pa.float64()),
    pa.field("rot_err_median_deg", pa.float64()),
    pa.field("trivial_ate_cm", pa.float64()),
    pa.field("trivial", pa.bool_()),
    pa.field("success", pa.bool_(), nullable=False),
    pa.field("runtime_s", pa.float64()),
    pa.field("failure", pa.string()),  # why it failed (crash, time-out, error, not evaluated); null otherwise
    pa.field("info", pa.string()),  # the method's own counts (registered, models, tracking losses, vocabulary), JSON
])

TOTALS_SCHEMA = pa.schema([
    pa.field("method", pa.string(), nullable=False),
    pa.field("label", pa.string(), nullable=False),
    pa.field("sequences", pa.int32(), nullable=False),
    pa.field("successes", pa.int32(), nullable=False),
    pa.field("trivial_successes", pa.int32(), nullable=False),
    pa.field("failures", pa.int32(), nullable=False),  # runs that crashed, timed out or errored
    *[pa.field(f"auc_{t:g}cm", pa.float64(), nullable=False) for t in AUC_THRESHOLDS_CM],
    pa.field("runtime_s", pa.float64()),  # total over the sequences with a known runtime
    pa.field("frames_per_s", pa.float64()),
])


@dataclass
class MethodPlan:
    method: str
    label: str | None
    skipped: str | None  # why it is not run / read, e.g. "skipped: install with pip install syncpose[orbslam3]"


def syncpose_label(ctx: RunContext) -> str | None:
    """The run's syncpose poses: ``syncpose-pass0``, else the newest ``syncmatch-pass*`` / ``rootsift-pass*``."""
    labels = pose_labels(ctx)
    if "syncpose-pass0" in labels:
        return "syncpose-pass0"
    ours = [label for label in labels if PoseSource(label).method in ("syncmatch", "rootsift")]
    return ours[-1] if ours else None  # pose_labels sorts newest pass last


def plan_methods(ctx: RunContext, methods: list[str], config: BaselineConfig) -> list[MethodPlan]:
    plans = []
    for method in methods:
        if method == SYNCPOSE:
            label = syncpose_label(ctx)
            plans.append(MethodPlan(method, label, None if label else
                                    "skipped: no syncpose poses in this run directory (run `syncpose annotate` first)"))
        elif method in METHODS or ":" in method:
            step = BaselineStep(ctx, method, config)
            plans.append(MethodPlan(method, step.label, step.unavailable))
        else:
            known = ", ".join((SYNCPOSE, *METHODS))
            plans.append(MethodPlan(method, None, f"skipped: unknown method (known: {known})"))
    return plans


def _runtime(ctx: RunContext, label: str, sequence: str) -> float | None:
    path = ctx.layout.poses(label, sequence)
    if path.exists():
        value = read_metadata(path).get("runtime_s")
        if value is not None:
            return float(value)
    record = read_run_record(ctx, label, sequence)
    return None if record is None else record.get("seconds")


def collect_rows(ctx: RunContext, plan: MethodPlan, sequences: list[str]) -> list[dict[str, Any]]:
    rows = []
    for sequence in sequences:
        row: dict[str, Any] = {"sequence": sequence, "method": plan.method, "label": plan.label, "success": False}
        path = ctx.layout.evaluation(plan.label, sequence)
        evaluation = read_manifest(path, "evaluations").to_pylist()[0] if path.exists() else {}
        for key in ("num_frames", "ate_se3_cm", "ate_sim3_cm", "rot_err_mean_deg", "rot_err_median_deg",
                    "trivial_ate_cm", "trivial"):
            row[key] = evaluation.get(key)
        row["success"] = bool(evaluation.get("success", False))
        poses = ctx.layout.poses(plan.label, sequence)
        row["num_posed"] = pq.ParquetFile(poses).metadata.num_rows if poses.exists() else 0
        row["runtime_s"] = _runtime(ctx, plan.label, sequence)
        record = read_run_record(ctx, plan.label, sequence) if plan.method != SYNCPOSE else None
        failure = None
        if record is not None and record.get("status") != "ok":
            failure = record.get("reason")
        elif evaluation.get("error"):
            failure = f"not evaluated: {evaluation['error']}"
        elif not evaluation:
            failure = "not evaluated"
        row["failure"] = failure
        info = (record or {}).get("info")
        if info is None and poses.exists():
            info = json.loads(read_metadata(poses).get("baseline_info", "{}"))
        row["info"] = json.dumps(info or {}, sort_keys=True, default=str)
        rows.append(row)
    return rows


def _complete(r: dict[str, Any]) -> bool:
    """A full trajectory was scored: the AUC counts only these (see stages.evaluate.summary)."""
    return r["ate_se3_cm"] is not None and r["failure"] is None and bool(r["num_frames"]) and (
        r["num_posed"] >= r["num_frames"])


def totals(plan: MethodPlan, rows: list[dict[str, Any]], frames_per_sequence: dict[str, int]) -> dict[str, Any]:
    runtimes = [r["runtime_s"] for r in rows if r["runtime_s"] is not None]
    frames = sum(frames_per_sequence.get(r["sequence"], 0) for r in rows if r["runtime_s"] is not None)
    total = float(sum(runtimes)) if runtimes else None
    out = {
        "method": plan.method, "label": plan.label, "sequences": len(rows),
        "successes": sum(r["success"] for r in rows),
        "trivial_successes": sum(r["success"] and bool(r["trivial"]) for r in rows),
        "failures": sum(r["failure"] is not None and not r["failure"].startswith("not evaluated") for r in rows),
        "runtime_s": total, "frames_per_s": frames / total if total else None,
    }
    for t in AUC_THRESHOLDS_CM:
        out[f"auc_{t:g}cm"] = float(sum(max(0.0, t - r["ate_se3_cm"]) for r in rows if _complete(r)))
    return out


def _fmt(value: Any, digits: int = 2) -> str:
    if value is None or (isinstance(value, float) and np.isnan(value)):
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def _table(headers: list[str], body: list[list[str]]) -> list[str]:
    esc = [[c.replace("|", "\\|").replace("\n", " ") for c in row] for row in body]
    return ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"] + [
        "| " + " | ".join(row) + " |" for row in esc]


def markdown(rows: list[dict[str, Any]], method_totals: list[dict[str, Any]], skipped: list[MethodPlan],
             plot_name: str | None, context: dict[str, str]) -> str:
    lines = ["# Methods benchmark", ""]
    lines += [f"- {k}: {v}" for k, v in context.items()]
    lines += ["", "## Per method", ""]
    headers = ["method", "sequences", "successes", "trivial successes", "failures"] + [
        f"AUC@{t:g}cm" for t in AUC_THRESHOLDS_CM] + ["runtime s", "frames/s"]
    lines += _table(headers, [[t["method"], str(t["sequences"]), str(t["successes"]), str(t["trivial_successes"]),
                               str(t["failures"])] + [_fmt(t[f"auc_{x:g}cm"]) for x in AUC_THRESHOLDS_CM]
                              + [_fmt(t["runtime_s"], 1), _fmt(t["frames_per_s"], 2)] for t in method_totals])
    lines += ["", "success = SE(3) ATE < 10 cm with a pose for every frame (ETH3D); AUC@thr = sum over sequences of "
              "max(0, thr - ATE) over complete trajectories; a trivial success has an ATE not clearly below the "
              "trivial reference (the ATE of a camera that never moves).", ""]
    if skipped:
        lines += ["## Skipped", ""] + [f"- {p.method}: {p.skipped}" for p in skipped] + [""]
    if plot_name:
        lines += [f"![cumulative SE(3) ATE]({plot_name})", ""]
    lines += ["## Per sequence", ""]
    headers = ["sequence", "method", "frames", "posed", "ATE SE(3) cm", "ATE Sim(3) cm", "rot mean deg",
               "rot median deg", "trivial ATE cm", "result", "runtime s", "failure"]
    body = []
    for r in sorted(rows, key=lambda r: (r["sequence"], r["method"])):
        result = "ok" if r["success"] else ("fail" if r["ate_se3_cm"] is not None else "error")
        if r["trivial"] and r["ate_se3_cm"] is not None:
            result += " (trivial)"
        body.append([r["sequence"], r["method"], _fmt(r["num_frames"]), _fmt(r["num_posed"]), _fmt(r["ate_se3_cm"]),
                     _fmt(r["ate_sim3_cm"]), _fmt(r["rot_err_mean_deg"]), _fmt(r["rot_err_median_deg"]),
                     _fmt(r["trivial_ate_cm"]), result, _fmt(r["runtime_s"], 1), r["failure"] or ""])
    lines += _table(headers, body)
    return "\n".join(lines) + "\n"


def cumulative_plot(rows: list[dict[str, Any]], methods: list[str], path: Path, max_cm: float = CURVE_MAX_CM) -> Path:
    """Fraction of sequences (complete trajectories) with SE(3) ATE below each threshold, per method."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    grid = np.linspace(0.0, max_cm, 401)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for method in methods:
        mine = [r for r in rows if r["method"] == method]
        if not mine:
            continue
        errors = np.array([r["ate_se3_cm"] for r in mine if _complete(r)], dtype=np.float64)
        fraction = [(errors <= x).sum() / len(mine) for x in grid]
        ax.plot(grid, fraction, label=f"{method} ({int((errors < 10.0).sum())}/{len(mine)} < 10 cm)")
    ax.set_xlabel("SE(3) ATE threshold (cm)")
    ax.set_ylabel("fraction of sequences below")
    ax.set_xlim(0, max_cm)
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    ax.set_title("Cumulative error curve (complete trajectories only)")
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    plt.close(fig)
    return Path(atomic_write_bytes(path, buffer.getvalue()))


def _write_parquet(rows: list[dict[str, Any]], schema: pa.Schema, path: Path) -> Path:
    table = pa.Table.from_pylist(rows, schema=schema)
    with atomic_open(path, "wb") as handle:
        pq.write_table(table, handle)
    return path


def run_benchmark(run_dir: Path, methods: list[str], config: BaselineConfig, out: Path | None = None,
                  force: bool = False, executor: Executor | None = None) -> dict[str, Any]:
    """Run, evaluate and gather; returns {"rows", "totals", "skipped", "outputs"} (see the module docstring).
    ``executor`` runs the units (default: one after another in this process)."""
    ctx = RunContext(RunConfig.load(run_dir))
    layout = ctx.layout
    out = Path(out) if out is not None else layout.root / "reports" / "methods"
    sequences = ctx.ingested_sequences()
    if not sequences:
        raise SystemExit(f"{layout.sequences}: no ingested sequence; run `syncpose ingest` on {run_dir} first")
    plans = plan_methods(ctx, methods, config)
    for plan in plans:
        if plan.skipped:
            log.warning("%s: %s", plan.method, plan.skipped)
            continue
        if plan.method != SYNCPOSE:
            run_stage(BaselineStep(ctx, plan.method, config), layout, force=force, executor=executor)
        run_stage(EvaluateStep(ctx, source=PoseSource(plan.label)), layout, force=force, executor=executor)
    frames_per_sequence = {s: read_manifest(layout.frames(s), "frames").num_rows for s in sequences}
    ran = [p for p in plans if not p.skipped]
    rows = [row for p in ran for row in collect_rows(ctx, p, sequences)]
    method_totals = [totals(p, [r for r in rows if r["method"] == p.method], frames_per_sequence) for p in ran]
    skipped = [p for p in plans if p.skipped]
    out.mkdir(parents=True, exist_ok=True)
    outputs = {
        "rows": _write_parquet(rows, ROWS_SCHEMA, out / "methods.parquet"),
        "totals": _write_parquet(method_totals, TOTALS_SCHEMA, out / "methods_totals.parquet"),
    }
    plot = None
    if ran:
        plot = cumulative_plot(rows, [p.method for p in ran], out / "methods_cumulative.png")
        outputs["plot"] = plot
    context = {
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "machine": f"{platform.node()} ({platform.machine()}, {os.cpu_count()} CPUs, {platform.python_version()})",
        "run directory": str(layout.root), "dataset": ctx.config.dataset,
        "sequences": str(len(sequences)), "time limit per sequence": f"{config.time_limit_s:g} s",
    }
    outputs["markdown"] = atomic_write_text(out / "methods.md", markdown(rows, method_totals, skipped,
                                                                        plot.name if plot else None, context))
    for t in method_totals:
        log.info("%s: %d/%d successes (%d trivial), AUC@2cm %.2f, AUC@8cm %.2f, %s", t["method"], t["successes"],
                 t["sequences"], t["trivial_successes"], t["auc_2cm"], t["auc_8cm"],
                 "runtime unknown" if t["runtime_s"] is None else f"{t['runtime_s']:.1f} s")
    for p in skipped:
        log.info("%s: %s", p.method, p.skipped)
    log.info("methods benchmark: %s", outputs["markdown"])
    return {"rows": rows, "totals": method_totals, "skipped": skipped, "outputs": outputs}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run-dir", type=Path, required=True, help="an ingested run directory")
    parser.add_argument("--methods", default=",".join(DEFAULT_METHODS),
                        help=f"comma-separated, from {', '.join((SYNCPOSE, *METHODS))} (default: all)")
    parser.add_argument("--time-limit", type=float, default=BaselineConfig().time_limit_s,
                        help="seconds per method and sequence before the run is killed")
    parser.add_argument("--threads", type=int, default=-1, help="threads per method (-1: all)")
    parser.add_argument("--orb-vocabulary", type=Path, help="the official ORBvoc.txt (else one is built per sequence)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, help="output folder (default <run-dir>/reports/methods)")
    parser.add_argument("--force", action="store_true", help="re-run units whose inputs did not change")
    parser.add_argument("--executor", choices=[k.value for k in ExecutorKind], default="local",
                        help="where units run: local (see --jobs) or ray")
    parser.add_argument("--jobs", "-j", type=int, default=1, help="units at a time (a local process pool when > 1)")
    parser.add_argument("--ray-address", help="join this Ray cluster (auto|HOST:PORT) with --executor ray")
    parser.add_argument("--retries", type=int, default=3, help="retries of a unit whose worker died")
    parser.add_argument("-v", "--verbose", action="store_true")
    args = parser.parse_args(argv)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    config = BaselineConfig(seed=args.seed, time_limit_s=args.time_limit, num_threads=args.threads)
    if args.orb_vocabulary:
        config.orbslam3.vocabulary = str(args.orb_vocabulary.resolve())
    setup_logging(args.verbose, RunConfig.load(args.run_dir).layout.logs)
    lock = RunDirLock(args.run_dir)
    try:
        lock.acquire()
    except RunDirBusy as exc:
        print(exc, file=sys.stderr)
        return 1
    try:
        try:
            executor = make_executor(args.executor, args.jobs, args.ray_address, args.retries)
        except (ExecutorUnavailable, ValueError) as exc:
            print(exc, file=sys.stderr)
            return 2
        with executor:
            result = run_benchmark(args.run_dir, methods, config, args.out, args.force, executor)
    finally:
        lock.release()
    print(result["outputs"]["markdown"].read_text(encoding="utf-8"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
