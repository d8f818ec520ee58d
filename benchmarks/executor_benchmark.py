"""Dataset throughput on the cores a machine has (docs/scaling-cluster.md): `annotate` as a user runs it.

Part 1: a 6-sequence synthetic dataset (``easy``, 640x480, 150 frames each), annotated three ways in one run:
the default (a process pool of min(cores, sequences) workers), ``--jobs 1`` (one unit at a time on one core)
and ``--executor ray`` on a local Ray instance (all cores). Targets on 2 cores: default >= 1.7x ``--jobs 1``,
Ray >= 1.5x.

Part 2: one 500-frame 640x480 sequence: the default (the unit alone in the command's process, its features
extracted in parallel chunks on every core) against ``--jobs 1`` (one core), end to end; target >= 1.4x, the
ATE unchanged to 0.01 cm (the benchmark checks whether the exported poses are identical too). ``--jobs 1`` runs
on one core (torch and OpenCV on one thread); a third row runs the default with the feature chunks off
(``SYNCPOSE_UNIT_CPUS=1``), which separates what the chunks gain from what threaded libraries gain.

Part 3 (``--noop N``): what each executor costs per unit on no-op units, start-up measured apart.

Every configuration is a fresh `annotate` process with the user's environment (no thread settings forced:
the executors set them per worker). Frames/s = frames of the dataset / wall time of the command.

    python benchmarks/executor_benchmark.py             # the full run (idle machine; about 25 min on 2 cores)
    python benchmarks/executor_benchmark.py --quick     # small sizes: 3 x 16 frames and 48 frames at 160x120
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(REPO))

DATASET_CONFIGS = (("default", [], {}), ("--jobs 1", ["--jobs", "1"], {}), ("--executor ray", ["--executor", "ray"], {}))
# The middle row isolates the feature chunks: every core for torch and OpenCV, but the frames in one stream.
SINGLE_CONFIGS = (("default (parallel features)", [], {}), ("default, features unchunked", [], {"SYNCPOSE_UNIT_CPUS": "1"}),
                  ("--jobs 1", ["--jobs", "1"], {}))
TARGETS = {"default": 1.7, "--executor ray": 1.5, "default (parallel features)": 1.4}


def render(root: Path, sequences: int, frames: int, width: int, height: int, seed: int) -> int:
    """Write ``sequences`` easy sequences below ``root``; returns the number of frames."""
    from stages.synth import family_config, write_sequence

    for k in range(sequences):
        write_sequence(root / f"easy_{k:02d}", family_config("easy", num_frames=frames, width=width, height=height),
                       seed + k)
    return sequences * frames


def annotate(root: Path, run: Path, extra: list[str], frames: int, env_extra: dict[str, str] | None = None) -> dict:
    env = dict(os.environ, PYTHONPATH=str(REPO), **(env_extra or {}))
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "pipeline.cli", "annotate", "--dataset", "folder", "--root", str(root),
                           "--run-dir", str(run), "--formats", "tum,colmap", *extra],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=6 * 3600)
    wall = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"annotate {' '.join(extra)} failed:\n{done.stderr[-3000:]}")
    records = [json.loads(p.read_text()) for p in (run / "state").rglob("*.json")]
    stage_s: dict[str, float] = {}
    for record in records:  # unit seconds summed per stage (units of a pool overlap: the sum can pass the wall)
        stage_s[record["stage"]] = round(stage_s.get(record["stage"], 0.0) + float(record.get("seconds") or 0.0), 2)
    return {"wall_s": round(wall, 2), "frames_per_s": round(frames / wall, 3), "stage_s": stage_s,
            "units": sum(r["status"] == "done" for r in records),
            "nodes_workers": len({r.get("worker") for r in records}),
            "ate_cm": _ate(run)}


def _ate(run: Path) -> dict[str, float | None]:
    from manifests import read_manifest

    out: dict[str, float | None] = {}
    for path in sorted((run / "reports").rglob("*.parquet")):
        for row in read_manifest(path, "evaluations").to_pylist():
            if row.get("pass") in (0, None):
                out[row["sequence"]] = row["ate_se3_cm"]
    return out


def _poses(run: Path) -> dict[str, bytes]:
    return {p.relative_to(run).as_posix(): p.read_bytes() for p in sorted((run / "exports").rglob("*.txt"))
            if not p.name.endswith("_runtime.txt")}


def compare(title: str, root: Path, frames: int, configs: tuple, work: Path) -> dict:
    rows = {}
    for k, (name, extra, env_extra) in enumerate(configs):
        print(f"  {title}: {name} ...", flush=True)
        rows[name] = annotate(root, work / f"run{k}", extra, frames, env_extra)
    base = rows["--jobs 1"]["wall_s"]
    reference_ate = rows["--jobs 1"]["ate_cm"]
    reference_poses = _poses(work / f"run{[c[0] for c in configs].index('--jobs 1')}")
    for k, (name, row) in enumerate(rows.items()):
        row["speedup_vs_jobs_1"] = round(base / row["wall_s"], 2)
        diffs = [abs(row["ate_cm"][s] - a) for s, a in reference_ate.items()
                 if a is not None and row["ate_cm"].get(s) is not None]
        row["max_ate_change_cm"] = round(max(diffs), 6) if diffs else None
        row["exports_identical"] = _poses(work / f"run{k}") == reference_poses
    return rows


def noop_overhead(tmp: Path, count: int) -> dict:
    """Per-unit cost on no-op units: a warm-up stage first (pool or Ray start-up), then ``count`` units."""
    from pipeline.config import RunConfig
    from pipeline.context import RunContext
    from pipeline.executors import make_executor
    from pipeline.executors.probe import NoopStage
    from pipeline.runner import run_stage

    results = {}
    for name, kind, jobs in (("--jobs 1", "local", 1), ("default (pool)", "local", None), ("ray", "ray", None)):
        run = tmp / f"noop-{kind}-{jobs}"
        ctx = RunContext(RunConfig(dataset="folder", root=str(tmp), run_dir=str(run)))
        with make_executor(kind, jobs) as executor:
            start = time.perf_counter()
            run_stage(NoopStage(ctx, 2, "warmup"), ctx.layout, executor=executor)
            startup = time.perf_counter() - start
            start = time.perf_counter()
            run_stage(NoopStage(ctx, count, "timed"), ctx.layout, executor=executor)
            per_unit = (time.perf_counter() - start) / count
        results[name] = {"startup_s": round(startup, 2), "per_unit_ms": round(1000 * per_unit, 2)}
    return results


def _table(title: str, rows: dict) -> list[str]:
    lines = [title, f"  {'configuration':30s} {'wall s':>8s} {'frames/s':>9s} {'speed-up':>9s} {'target':>7s} "
                    f"{'max ATE change cm':>18s} {'same exports':>13s}"]
    for name, row in rows.items():
        target = f">={TARGETS[name]:.1f}" if name in TARGETS else ""
        change = "-" if row["max_ate_change_cm"] is None else f"{row['max_ate_change_cm']:.6f}"
        lines.append(f"  {name:30s} {row['wall_s']:8.1f} {row['frames_per_s']:9.2f} {row['speedup_vs_jobs_1']:9.2f} "
                     f"{target:>7s} {change:>18s} {str(row['exports_identical']):>13s}")
    for name, row in rows.items():
        lines.append(f"    {name}: unit seconds per stage " + ", ".join(f"{k} {v:.1f}" for k, v in row["stage_s"].items()))
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes (a smoke run, not the measurement)")
    parser.add_argument("--noop", type=int, default=None, help="no-op units for the per-unit cost (0: skip; "
                                                                "default 200, quick 40)")
    parser.add_argument("--skip-dataset", action="store_true")
    parser.add_argument("--skip-single", action="store_true")
    parser.add_argument("--out", type=Path, default=HERE / "results")
    args = parser.parse_args(argv)
    if args.quick:
        sequences, seq_frames, long_frames, (width, height) = 3, 16, 48, (160, 120)
    else:
        sequences, seq_frames, long_frames, (width, height) = 6, 150, 500, (640, 480)
    noop = (40 if args.quick else 200) if args.noop is None else args.noop
    from stages.common.cpus import available_cores

    result: dict = {"cores": available_cores(), "quick": args.quick, "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    lines = []
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        if not args.skip_dataset:
            frames = render(tmp / "dataset", sequences, seq_frames, width, height, 500)
            title = f"{sequences} x easy, {seq_frames} frames, {width}x{height} ({result['cores']} cores)"
            result["dataset"] = {"title": title, "rows": compare(title, tmp / "dataset", frames, DATASET_CONFIGS,
                                                                 tmp / "dataset_runs")}
            lines += _table(f"annotate on {title}:", result["dataset"]["rows"])
        if not args.skip_single:
            frames = render(tmp / "single", 1, long_frames, width, height, 900)
            title = f"1 x easy, {long_frames} frames, {width}x{height} ({result['cores']} cores)"
            result["single"] = {"title": title, "rows": compare(title, tmp / "single", frames, SINGLE_CONFIGS,
                                                                tmp / "single_runs")}
            lines += _table(f"annotate on {title}:", result["single"]["rows"])
        if noop:
            result["noop_units"] = noop
            result["overhead"] = noop_overhead(tmp / "noop", noop)
            lines.append(f"no-op units ({noop}): start-up and cost per unit")
            for name, row in result["overhead"].items():
                lines.append(f"  {name:18s} start-up {row['startup_s']:6.2f} s   {row['per_unit_ms']:7.2f} ms/unit")
    print("\n".join(lines))
    args.out.mkdir(parents=True, exist_ok=True)
    name = "executor_benchmark_quick" if args.quick else "executor_benchmark"
    (args.out / f"{name}.json").write_text(json.dumps(result, indent=2) + "\n")
    (args.out / f"{name}.md").write_text("```\n" + "\n".join(lines) + "\n```\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
