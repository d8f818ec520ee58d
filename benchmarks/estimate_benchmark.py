"""Estimator speed and scaling: frames per second per stage, and time and memory against sequence length.

Part 1 (throughput): one ``easy`` sequence at 640x480 (``--quick``: 320x240), annotated with the
``rootsift`` backend; frames per second of features, match, sync, refine and end to end, from the units'
own run times (state records), plus the wall time of the whole command.

Part 2 (scaling): ``long_loop`` sequences of N = 250 / 500 / 1000 / 2000 frames (``--quick``: 100 / 200 /
400) at a reduced resolution, each annotated in its own process; prints time(2N) / time(N) per doubling
(target <= 2.2) and the peak resident memory of each process (it should not grow with N beyond the
manifests). All numbers come from this one run.

Usage: python benchmarks/estimate_benchmark.py [--quick] [--out DIR] [--skip-throughput|--skip-scaling]
       [--sizes 250,500,1000,2000] [--scaling-resolution 160x120]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(REPO))

from stages.synth import family_config, write_sequence  # noqa: E402

STAGES = ("features", "match", "sync", "refine")
CHILD = """
import resource, sys, time
from typer.testing import CliRunner
from pipeline.cli import app
start = time.perf_counter()
result = CliRunner().invoke(app, sys.argv[1:])
elapsed = time.perf_counter() - start
print("RESULT", result.exit_code, elapsed, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
if result.exit_code not in (0, 1):
    print(result.output)
"""


def run_annotate(root: Path, run: Path, extra: list[str]) -> tuple[float, float]:
    """annotate in a fresh process -> (seconds, peak RSS in MiB)."""
    args = ["annotate", "--dataset", "folder", "--root", str(root), "--run-dir", str(run), "--until", "refine", *extra]
    proc = subprocess.run([sys.executable, "-c", CHILD, *args], cwd=REPO, capture_output=True, text=True)
    line = next((x for x in proc.stdout.splitlines() if x.startswith("RESULT")), None)
    if line is None:
        raise SystemExit(f"annotate did not finish:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    _, code, seconds, rss_kib = line.split()
    if int(code) not in (0, 1):
        raise SystemExit(f"annotate exited {code}:\n{proc.stdout[-3000:]}")
    return float(seconds), int(rss_kib) / 1024.0


def stage_seconds(run: Path) -> dict[str, float]:
    out = {}
    for stage in STAGES:
        records = list((run / "state" / stage).rglob("*.json"))
        out[stage] = sum(json.loads(p.read_text())["seconds"] for p in records)
    return out


def throughput(work: Path, frames: int, width: int, height: int) -> list[str]:
    root = work / "throughput"
    write_sequence(root / "easy_video", family_config("easy", num_frames=frames, width=width, height=height), 7001)
    run = work / "throughput_run"
    wall, rss = run_annotate(root, run, ["--force"])
    secs = stage_seconds(run)
    total = sum(secs.values())
    lines = [f"## Throughput: easy, {frames} frames at {width}x{height}, rootsift, 2 CPU cores", "",
             "| stage | seconds | frames/s | share |", "|---|---|---|---|"]
    for stage in STAGES:
        lines.append(f"| {stage} | {secs[stage]:.1f} | {frames / max(secs[stage], 1e-9):.1f} | {secs[stage] / total:.0%} |")
    lines.append(f"| estimator (sum) | {total:.1f} | {frames / total:.2f} | 100% |")
    lines.append(f"| whole command (incl. ingest, start-up) | {wall:.1f} | {frames / wall:.2f} | |")
    lines.append(f"\npeak RSS {rss:.0f} MiB")
    return lines


def scaling(work: Path, sizes: list[int], width: int, height: int, constant_spacing: bool = False) -> list[str]:
    """``long_loop`` of N frames goes round the room twice whatever N (denser frames for larger N); with
    ``constant_spacing`` it goes round 2 N / 900 times instead, so every N has the same motion per frame and
    a longer sequence is a longer video."""
    rows = []
    tag = "_spaced" if constant_spacing else ""
    for n in sizes:
        root = work / f"scaling{tag}_{n}"
        config = family_config("long_loop", num_frames=n, width=width, height=height)
        if constant_spacing:
            config = dataclasses.replace(config, trajectory=dataclasses.replace(config.trajectory, loops=2.0 * n / 900))
        write_sequence(root / f"long_loop_{n}", config, 7100)
        seconds, rss = run_annotate(root, work / f"scaling{tag}_{n}_run", ["--force"])
        secs = stage_seconds(work / f"scaling{tag}_{n}_run")
        rows.append((n, seconds, sum(secs.values()), rss))
        print(f"N={n}: {seconds:.1f} s wall, {sum(secs.values()):.1f} s estimator, {rss:.0f} MiB", flush=True)
    lines = [f"## Scaling: long_loop at {width}x{height}, rootsift"
             + (", constant motion per frame (2 N / 900 loops)" if constant_spacing else ", two loops whatever N"), "",
             "| N | wall s | estimator s | time(N)/time(N/2) | peak RSS MiB | RSS / RSS(first) |", "|---|---|---|---|---|---|"]
    for k, (n, wall, est, rss) in enumerate(rows):
        ratio = f"{est / rows[k - 1][2]:.2f}" if k else "-"
        lines.append(f"| {n} | {wall:.1f} | {est:.1f} | {ratio} | {rss:.0f} | {rss / rows[0][3]:.2f} |")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", type=Path, default=HERE / "results")
    parser.add_argument("--skip-scaling", action="store_true")
    parser.add_argument("--skip-throughput", action="store_true")
    parser.add_argument("--sizes", help="comma-separated scaling lengths (default 250,500,1000,2000; quick 100,200,400)")
    parser.add_argument("--constant-spacing", action="store_true",
                        help="scaling sequences with the same motion per frame (longer paths), not denser frames")
    parser.add_argument("--scaling-resolution", help="WxH of the scaling sequences (default 320x240; quick 160x120)")
    args = parser.parse_args(argv)
    work = args.out / "estimate_work"
    start = time.perf_counter()
    sizes = [int(v) for v in args.sizes.split(",")] if args.sizes else ([100, 200, 400] if args.quick else [250, 500, 1000, 2000])
    width, height = (int(v) for v in (args.scaling_resolution or ("160x120" if args.quick else "320x240")).split("x"))
    lines: list[str] = []
    if not args.skip_throughput:
        lines = throughput(work, 150, 320, 240) if args.quick else throughput(work, 150, 640, 480)
    if not args.skip_scaling:
        lines += [""] + scaling(work, sizes, width, height, args.constant_spacing)
    text = "\n".join(lines) + "\n"
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "estimate_benchmark.md").write_text(text)
    print(f"done in {time.perf_counter() - start:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
