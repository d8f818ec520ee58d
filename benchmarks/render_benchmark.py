"""Synthetic renderer throughput: frames per second at 640x480 (and 739x458) on this machine's CPUs.

Measures, in one run and on the same scene and poses:
  * raycast only (Open3D ``RaycastingScene.cast_rays``),
  * a shaded frame (textures, lights, shadows),
  * a full frame as written to disk (shading + depth and colour sensor models + motion blur + PNG
    encoding),
at 640x480, plus the full frame at 739x458 (ETH3D's size) and 320x240 (the demo's), and prints
ratios between them. torch/numpy threads are left as they are.

Usage: python benchmarks/render_benchmark.py [--quick] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from stages.synth import family_config, prepare_sequence  # noqa: E402
from stages.synth.render import Renderer  # noqa: E402
from stages.synth.sensor import ColorCamera, depth_sensor, depth_to_png_units  # noqa: E402
from stages.synth.writer import _project  # noqa: E402


def _time(fn, repeats: int) -> float:
    """Median seconds per call over ``repeats`` calls after one warm-up."""
    fn(0)
    times = []
    for i in range(repeats):
        start = time.perf_counter()
        fn(i + 1)
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def bench_resolution(width: int, height: int, frames: int, seed: int, out_dir: Path) -> dict[str, float]:
    config = family_config("easy", num_frames=frames + 2, width=width, height=height)
    setup = prepare_sequence(config, seed)
    K = config.intrinsics
    renderer = Renderer(setup.scene, K, width, height, shadows=config.scene.shadows, ambient=config.scene.ambient)
    camera = ColorCamera(config.sensor, 1.0 / config.fps)

    def raycast(i: int) -> None:
        renderer.cast(setup.poses[i])

    def shaded(i: int) -> None:
        renderer.render(setup.poses[i], setup.schedule(float(setup.rel_times[i])))

    def full(i: int) -> None:
        t0 = float(setup.rel_times[i])
        frame = renderer.render(setup.poses[i], setup.schedule(t0))
        rng = np.random.default_rng(i)
        depth = depth_sensor(frame, config.sensor, K[0], rng)
        rgb = camera.capture(frame, rng, lambda p, tau: _project(setup.path.world_from_cam(np.array([t0 + tau]))[0], K, p))
        cv2.imwrite(str(out_dir / "rgb.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(out_dir / "depth.png"), depth_to_png_units(depth))

    result = {"raycast_s": _time(raycast, frames), "shaded_s": _time(shaded, frames), "full_s": _time(full, frames)}
    result["full_fps"] = 1.0 / result["full_s"]
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer frames (for CI / run_all)")
    parser.add_argument("--out", type=Path, default=None, help="folder for render_benchmark.json")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    frames = 3 if args.quick else 10
    with tempfile.TemporaryDirectory() as tmp:
        tmp_dir = Path(tmp)
        main_res = bench_resolution(640, 480, frames, args.seed, tmp_dir)
        eth = bench_resolution(739, 458, frames, args.seed, tmp_dir)
        demo = bench_resolution(320, 240, frames, args.seed, tmp_dir)
    summary = {
        "cpus": os.cpu_count(),
        "machine": platform.machine(),
        "frames_per_measurement": frames,
        "640x480": main_res,
        "739x458": eth,
        "320x240": demo,
        "ratios": {
            "full_vs_raycast_640x480": main_res["full_s"] / main_res["raycast_s"],
            "full_vs_shaded_640x480": main_res["full_s"] / main_res["shaded_s"],
            "739x458_vs_640x480_full": eth["full_s"] / main_res["full_s"],
            "320x240_vs_640x480_full": demo["full_s"] / main_res["full_s"],
        },
    }
    print(f"render_benchmark ({summary['cpus']} CPUs, median of {frames} frames, easy family):")
    for name in ("640x480", "739x458", "320x240"):
        r = summary[name]
        print(f"  {name}: full frame {r['full_fps']:.2f} frames/s ({1000 * r['full_s']:.0f} ms; shaded {1000 * r['shaded_s']:.0f} ms, "
              f"raycast only {1000 * r['raycast_s']:.0f} ms)")
    ratios = summary["ratios"]
    print(f"  ratios: full/raycast {ratios['full_vs_raycast_640x480']:.1f}x, full/shaded {ratios['full_vs_shaded_640x480']:.2f}x, "
          f"739x458/640x480 {ratios['739x458_vs_640x480_full']:.2f}x, 320x240/640x480 {ratios['320x240_vs_640x480_full']:.2f}x")
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "render_benchmark.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
