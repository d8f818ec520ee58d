"""Mesh export memory and time: TSDF fusion of a long synthetic sequence at 320x240 in bounded memory.

Renders one ``long_loop`` sequence (goes round the room, revisits) of each size, ingests it, and runs
``syncpose export --format mesh --source gt`` in its own process; the peak RSS of that process (from
``wait4``) is what the benchmark reports, with the fusion time, the voxel blocks used and the mesh size.
Bounded memory means the peak stays flat as the frame count grows: frames are read one at a time and the
block count is capped (``MeshConfig.max_blocks``).

Usage:
  python benchmarks/mesh_benchmark.py --quick            # 100 and 200 frames (a couple of minutes on 2 cores)
  python benchmarks/mesh_benchmark.py                    # 500 and 2,000 frames (the full run)
  python benchmarks/mesh_benchmark.py --sizes 2000 --voxel 0.02 --out /tmp/meshbench
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from stages.synth import family_config, write_sequences  # noqa: E402


def run_measured(args: list[str], env: dict[str, str]) -> tuple[int, float, float, str]:
    """Run a command; (exit code, seconds, peak RSS in MB, output tail)."""
    start = time.perf_counter()
    with tempfile.TemporaryFile("w+") as log:
        proc = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=REPO)
        _, status, usage = os.wait4(proc.pid, 0)
        seconds = time.perf_counter() - start
        log.seek(0)
        tail = log.read()[-3000:]
    code = os.waitstatus_to_exitcode(status)
    return code, seconds, usage.ru_maxrss / 1024.0, tail  # ru_maxrss is in KiB on Linux


def bench(size: int, root: Path, voxel: float, seed: int) -> dict:
    data, run = root / f"data_{size}", root / f"run_{size}"
    config = family_config("long_loop", num_frames=size, width=320, height=240)
    start = time.perf_counter()
    names = [p.name for p in write_sequences(data, 1, config, seed=seed, prefix=f"loop{size}")]
    render_s = time.perf_counter() - start
    env = dict(os.environ, PYTHONPATH=str(REPO))
    cli = [sys.executable, "-m", "pipeline.cli"]
    code, ingest_s, _, tail = run_measured([*cli, "ingest", "--dataset", "folder", "--root", str(data),
                                            "--run-dir", str(run)], env)
    if code != 0:
        raise SystemExit(f"ingest of {size} frames failed:\n{tail}")
    code, export_s, rss_mb, tail = run_measured([*cli, "export", "--run-dir", str(run), "--format", "mesh",
                                                 "--source", "gt", "--voxel", str(voxel), "--force"], env)
    if code != 0:
        raise SystemExit(f"mesh export of {size} frames failed:\n{tail}")
    line = next((x for x in tail.splitlines() if "mesh with" in x), "")
    ply = run / "exports" / "gt" / "mesh" / f"{names[0]}.ply"
    return {"frames": size, "resolution": "320x240", "voxel_m": voxel, "render_s": round(render_s, 1),
            "ingest_s": round(ingest_s, 1), "export_s": round(export_s, 1), "peak_rss_mb": round(rss_mb, 1),
            "ply_mb": round(ply.stat().st_size / 1e6, 1), "log": line.split("INFO", 1)[-1].strip()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="100 and 200 frames instead of 500 and 2,000")
    parser.add_argument("--sizes", type=str, default=None, help="comma-separated frame counts")
    parser.add_argument("--voxel", type=float, default=0.01)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="folder for the data and runs (default: a temp folder)")
    args = parser.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")] if args.sizes else ([100, 200] if args.quick else [500, 2000])
    root = args.out or Path(tempfile.mkdtemp(prefix="mesh_bench_"))
    root.mkdir(parents=True, exist_ok=True)
    print(f"mesh benchmark: sizes {sizes}, 320x240, voxel {args.voxel} m, {os.cpu_count()} CPUs, "
          f"{platform.processor() or platform.machine()}, data in {root}", flush=True)
    results = []
    for size in sizes:
        result = bench(size, root, args.voxel, args.seed)
        results.append(result)
        print(f"{size:>6} frames: export {result['export_s']:.1f} s ({size / result['export_s']:.1f} frames/s incl. start-up), "
              f"peak RSS {result['peak_rss_mb']:.0f} MB, PLY {result['ply_mb']:.1f} MB | {result['log']}", flush=True)
    if len(results) > 1:
        growth = results[-1]["peak_rss_mb"] / results[0]["peak_rss_mb"]
        print(f"peak RSS x{growth:.2f} for x{results[-1]['frames'] / results[0]['frames']:.1f} frames")
    print(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
