"""Estimator accuracy on the synthetic difficulty suite, sparse keyframes and the real TUM sample.

Renders one sequence per family of the suite (seeds disjoint from the tests'; the real-like variants and the
self-calibration families misregistered_depth_large / time_offset_depth_scale included), a sparse-keyframe variant of three of them
(the same camera path sampled at 1/8 of the frame rate: every 8th frame, wide baselines), runs
``syncpose annotate`` on them and on ``../shared/data/tum_fr1_rpy_head``, and prints per sequence: SE(3)
and Sim(3) ATE, rotation error, the trivial reference, success, the estimator's own likely-failed flag
and whether refinement was kept; then the flag against the actual success. Tables go to
``<out>/accuracy.md`` and ``.csv``.

Usage: python benchmarks/accuracy_benchmark.py [--quick] [--out DIR] [--frames N] [--width W --height H]
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from manifests import read_manifest  # noqa: E402
from stages.synth import FAMILIES, family_config, write_sequence  # noqa: E402

TUM_SAMPLE = HERE.parent.parent / "shared" / "data" / "tum_fr1_rpy_head"
SEED = 9000  # the tests use seeds below 1000
QUICK_FAMILIES = ["easy", "low_texture", "fast_motion", "real_easy"]  # real_easy: the real-like sensor profile


def render_suite(root: Path, frames: int, width: int, height: int, families: list[str], seed: int = SEED) -> None:
    for k, family in enumerate(families):
        n = frames * 3 if family == "long_loop" else frames
        write_sequence(root / family, family_config(family, num_frames=n, width=width, height=height), seed + k)
    # Every 8th frame (the same path at 1/8 of the frame rate): wide baselines; fast motion is meant to be hard.
    for k, family in enumerate(("easy", "low_texture", "fast_motion")):
        if family in families:
            conf = family_config(family, num_frames=frames, width=width, height=height, fps=30.0 / 8)
            write_sequence(root / f"sparse_{family}", conf, seed + 100 + k)


def annotate(root: Path, run: Path, dataset: str, extra: list[str]) -> float:
    from typer.testing import CliRunner

    from pipeline.cli import app

    start = time.perf_counter()
    result = CliRunner().invoke(app, ["annotate", "--dataset", dataset, "--root", str(root), "--run-dir", str(run),
                                      "--formats", "tum", *extra])
    if result.exit_code not in (0, 1):
        print(result.output)
        raise SystemExit(f"annotate failed on {root} (exit {result.exit_code})")
    return time.perf_counter() - start


def collect(run: Path, label: str) -> list[dict]:
    report = read_manifest(run / "reports" / f"{label}.parquet", "evaluations").to_pylist()
    rows = []
    for r in report:
        quality_path = run / "manifests" / "quality" / label / f"{r['sequence']}.parquet"
        q = read_manifest(quality_path, "quality").to_pylist()[0] if quality_path.exists() else {}
        rows.append({"sequence": r["sequence"], "frames": r["num_frames"], "posed": r["num_estimated"],
                     "ate_se3_cm": r["ate_se3_cm"], "ate_sim3_cm": r["ate_sim3_cm"],
                     "rot_err_mean_deg": r.get("rot_err_mean_deg"), "trivial_ate_cm": r.get("trivial_ate_cm"),
                     "success": r["success"], "depth_agreement": q.get("depth_agreement"),
                     "likely_failed": q.get("likely_failed"),
                     "refinement": q.get("refinement"), "refinement_gain": q.get("refinement_gain"),
                     "poses_from_pass": q.get("poses_from_pass"),
                     "runtime_s": q.get("runtime_s"), "reason": q.get("reason")})
    return rows


def _fmt(v: object) -> str:
    if isinstance(v, float):
        return f"{v:.2f}"
    return "" if v is None else str(v)


def markdown(rows: list[dict]) -> str:
    cols = list(rows[0])
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(_fmt(r[c]) for c in cols) + " |" for r in rows]
    flagged = [r for r in rows if r["likely_failed"] is not None]
    table = {(f, s): sum(1 for r in flagged if bool(r["likely_failed"]) == f and r["success"] == s)
             for f in (True, False) for s in (True, False)}
    lines += ["", "| flag \\ actual | success | failure |", "|---|---|---|",
              f"| likely failed | {table[(True, True)]} | {table[(True, False)]} |",
              f"| looks ok | {table[(False, True)]} | {table[(False, False)]} |"]
    return "\n".join(lines) + "\n"


def passes_markdown(first: list[dict], last: list[dict]) -> str:
    """Pass 0 against pass 1 (after fine-tuning) per sequence: SE(3) / Sim(3) ATE and rotation error."""
    cell = lambda r: "" if r is None else (f"{_fmt(r['ate_se3_cm'])} / {_fmt(r['ate_sim3_cm'])} / "  # noqa: E731
                                          f"{_fmt(r['rot_err_mean_deg'])}" + ("" if r["success"] else " (fail)"))
    by_seq = {r["sequence"]: r for r in last}
    lines = ["| sequence | pass 0: ATE SE(3) / Sim(3) cm / rot deg | pass 1 | pass 1 - pass 0 SE(3) cm | pass 1 kept |",
             "|---|---|---|---|---|"]
    for r in first:
        other = by_seq.get(r["sequence"])
        diff = "" if other is None or other["ate_se3_cm"] is None or r["ate_se3_cm"] is None else \
            f"{other['ate_se3_cm'] - r['ate_se3_cm']:+.2f}"
        source = None if other is None else other.get("poses_from_pass")
        kept = "" if source is None else ("its own poses" if source == 1 else f"pass {source}'s poses")
        lines.append(f"| {r['sequence']} | {cell(r)} | {cell(other)} | {diff} | {kept} |")
    ok = [sum(bool(r["success"]) for r in rows) for rows in (first, last)]
    lines.append(f"| successes | {ok[0]}/{len(first)} | {ok[1]}/{len(last)} | | |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="320x240, 40 frames, four families (" + ", ".join(QUICK_FAMILIES) + ")")
    parser.add_argument("--out", type=Path, default=HERE / "results")
    parser.add_argument("--work", type=Path, default=None, help="folder for rendered data and runs")
    parser.add_argument("--frames", type=int, default=None)
    parser.add_argument("--width", type=int, default=None)
    parser.add_argument("--height", type=int, default=None)
    parser.add_argument("--families", default=None, help="comma-separated (default: all)")
    parser.add_argument("--no-real", action="store_true", help="skip the real TUM sample")
    parser.add_argument("--seed", type=int, default=SEED, help=f"first seed of the rendered suite (default {SEED})")
    parser.add_argument("--args", default="", help="extra annotate arguments, e.g. '--backend syncmatch'")
    args = parser.parse_args(argv)
    frames = args.frames or (40 if args.quick else 150)
    width = args.width or (320 if args.quick else 640)
    height = args.height or (240 if args.quick else 480)
    families = args.families.split(",") if args.families else (QUICK_FAMILIES if args.quick else list(FAMILIES))
    work = args.work or (args.out / "accuracy_work")
    extra = args.args.split()
    backend = extra[extra.index("--backend") + 1] if "--backend" in extra else "rootsift"
    label = f"{backend}-pass0"
    pass1 = f"{backend}-pass1"  # the learned backend fine-tunes and runs a second pass
    render_suite(work / "suite", frames, width, height, families, args.seed)
    runs = [work / "run_suite"]
    seconds = annotate(work / "suite", work / "run_suite", "folder", extra)
    print(f"suite annotated in {seconds:.0f} s")
    if not args.no_real and (TUM_SAMPLE / "rgb.txt").exists():
        seconds = annotate(TUM_SAMPLE.parent, work / "run_tum", "tum", extra)
        runs.append(work / "run_tum")
        print(f"real sample annotated in {seconds:.0f} s")
    rows = [r for run in runs for r in collect(run, label)]
    tuned = [r for run in runs if (run / "reports" / f"{pass1}.parquet").exists() for r in collect(run, pass1)]
    text = markdown(tuned or rows)
    if tuned:
        text = f"Last pass ({pass1}):\n\n{text}\nPass 0 against pass 1:\n\n{passes_markdown(rows, tuned)}"
        rows = tuned
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "accuracy.md").write_text(f"{width}x{height}, {frames} frames per family (long_loop x3), "
                                          f"seeds from {args.seed}\n\n" + text)
    with open(args.out / "accuracy.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
