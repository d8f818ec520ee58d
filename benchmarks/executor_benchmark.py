"""Executors compared in one run (README "Scaling out"): wall time and units per second of `annotate` with the
local executor (1 job), `--jobs 2` (process pool) and Ray with 2 workers (a local instance), on a small
synthetic suite and on the demo dataset; and the per-unit cost of each executor on no-op units (startup
measured apart).

    python benchmarks/executor_benchmark.py [--sequences 6] [--frames 12] [--no-demo] [--noop 200] [--out benchmarks/results]

Every annotate run is a subprocess with one BLAS/OpenMP thread per process, so 2 workers use 2 cores.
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

THREADS = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
CONFIGS = (("local, 1 job", []), ("local, --jobs 2", ["--jobs", "2"]),
           ("ray, 2 workers", ["--executor", "ray", "--jobs", "2"]))


def render(root: Path, sequences: int, frames: int) -> None:
    from stages.synth import family_config, write_sequence

    for k in range(sequences):
        write_sequence(root / f"easy_{k:02d}", family_config("easy", num_frames=frames, width=160, height=120), 300 + k)


def annotate(root: Path, run: Path, extra: list[str], dataset: str = "folder") -> dict:
    env = dict(os.environ, PYTHONPATH=str(REPO), **THREADS)
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "pipeline.cli", "annotate", "--dataset", dataset, "--root", str(root),
                           "--run-dir", str(run), "--formats", "tum,colmap", *extra],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=1800)
    wall = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"annotate {' '.join(extra)} failed:\n{done.stderr[-3000:]}")
    records = [json.loads(p.read_text()) for p in (run / "state").rglob("*.json")]
    units = sum(r["status"] == "done" for r in records)
    work = sum(r["seconds"] for r in records)
    return {"wall_s": round(wall, 2), "units": units, "units_per_s": round(units / wall, 3),
            "unit_seconds_sum": round(work, 2)}


def noop_overhead(tmp: Path, count: int) -> dict:
    """Per-unit cost on no-op units: a warm-up stage first (pool or Ray start-up), then ``count`` units."""
    from pipeline.config import RunConfig
    from pipeline.context import RunContext
    from pipeline.executors import make_executor
    from pipeline.executors.probe import NoopStage
    from pipeline.runner import run_stage

    os.environ.update(THREADS)
    results = {}
    for name, kind, jobs in (("local, 1 job", "local", 1), ("local, --jobs 2", "local", 2),
                             ("ray, 2 workers", "ray", 2)):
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequences", type=int, default=6)
    parser.add_argument("--frames", type=int, default=12)
    parser.add_argument("--noop", type=int, default=200)
    parser.add_argument("--no-demo", action="store_true", help="skip the demo dataset")
    parser.add_argument("--out", type=Path, default=HERE / "results")
    args = parser.parse_args()
    import logging

    logging.getLogger("syncpose").setLevel(logging.WARNING)
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        render(tmp / "data", args.sequences, args.frames)
        datasets = {f"{args.sequences} x easy, {args.frames} frames, 160x120": ("folder", tmp / "data")}
        if not args.no_demo:
            datasets["demo (3 sequences, as `make annotate`)"] = ("demo", tmp / "demo_data")
        annotate_results = {}
        for d, (title, (dataset, root)) in enumerate(datasets.items()):
            rows = {name: annotate(root, tmp / f"run{d}_{k}", extra, dataset) for k, (name, extra) in enumerate(CONFIGS)}
            base = rows["local, 1 job"]["wall_s"]
            for row in rows.values():
                row["speedup_vs_1_job"] = round(base / row["wall_s"], 2)
            annotate_results[title] = rows
        noop = noop_overhead(tmp, args.noop)
    result = {"cpus": os.cpu_count(), "annotate": annotate_results, "noop_units": args.noop, "overhead": noop}
    for title, rows in annotate_results.items():
        print(f"annotate on {title} ({os.cpu_count()} CPUs):")
        print(f"  {'executor':18s} {'wall s':>8s} {'units':>6s} {'units/s':>8s} {'speed-up':>9s} {'sum of unit s':>14s}")
        for name, row in rows.items():
            print(f"  {name:18s} {row['wall_s']:8.1f} {row['units']:6d} {row['units_per_s']:8.2f} "
                  f"{row['speedup_vs_1_job']:9.2f} {row['unit_seconds_sum']:14.1f}")
    print(f"no-op units ({args.noop}): start-up and cost per unit")
    for name, row in noop.items():
        print(f"  {name:18s} start-up {row['startup_s']:6.2f} s   {row['per_unit_ms']:7.2f} ms/unit")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "executor_benchmark.json").write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
