"""Wide-baseline pairwise registration with learned vs RootSIFT features (README "Training").

For frame pairs 10, 20 and 40 apart, on synthetic sequences no checkpoint saw (seeds 70000+; the shipped
checkpoint trained on seeds derived from 50000) and on the real TUM sample (``../shared/data/
tum_fr1_rpy_head``, Freiburg 1 intrinsics and distortion), every feature backend goes through the same
registration: the features stage's ``extract_sequence`` into a feature store, then
``stages.common.registration.register_pairs`` (ratio-test matches, WP-RANSAC, inlier refits). Errors are
those of ``cam_i_from_cam_j`` against the ground truth; success = rotation < 5 deg and translation < 10 cm.

    python benchmarks/features_benchmark.py [--quick] [--finetune] [--checkpoint NAME=PATH ...] [--out DIR]

Backends: ``random`` (syncmatch, seeded random initialisation), ``shipped`` (syncmatch,
checkpoints/syncmatch_synth_v1.pt), ``rootsift``; ``--checkpoint`` adds more. ``--finetune`` also runs the
pipeline's finetune stage (``FinetuneStep``, default ``FinetuneConfig``: no ground truth read) from the
shipped checkpoint on each data group's own sequences and adds that checkpoint as ``fine-tuned``.

``--adapted`` runs the other benchmark, the keypoint path's fine-tuning (docs/finetune-keypoints.md): per
sequence (each synthetic family, and the TUM sample), the pipeline's pass 0 (rootsift), then its finetune
unit (trained on that sequence's own pass 0, no ground truth), then the sequence's held-aside frame pairs
(8, 12 and 16 frames apart, never trained on) registered with plain RootSIFT and with the adapted
descriptors; errors against the ground truth, median inliers, and the fine-tuning's cost as a share of the
pass-0 estimator time:

    python benchmarks/features_benchmark.py --adapted [--quick] [--families a,b] [--frames N] [--no-tum] [--pass1]
"""

from __future__ import annotations

import argparse
import csv
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

TUM_SAMPLE = next((p for p in (HERE.parent.parent / "shared" / "data" / "tum_fr1_rpy_head",
                   Path("/work/shared/data/tum_fr1_rpy_head")) if (p / "rgb.txt").is_file()),
                  HERE.parent.parent / "shared" / "data" / "tum_fr1_rpy_head")
SEED = 70000
FAMILIES = ("easy", "lighting_change", "depth_holes")
GAPS = (10, 20, 40)
ROT_OK, TRANS_OK = 5.0, 0.10


def render(root: Path, frames: int, families: tuple[str, ...]) -> list[Path]:
    from stages.synth import family_config, write_sequence

    return [write_sequence(root / f"{family}_unseen", family_config(family, num_frames=frames, width=320, height=240),
                           SEED + k) for k, family in enumerate(families)]


def ingest(folder: Path, kind: str, name: str | None = None):  # noqa: ANN201
    from stages.ingest import IngestConfig, SequenceRef, ingest_sequence

    return ingest_sequence(SequenceRef(name or folder.name, folder, "train"), kind, IngestConfig()).frames


def finetune(root: Path, kind: str, run_dir: Path, steps: int | None) -> Path:
    """Run ingest and the finetune stage (from the shipped checkpoint) on ``root``; -> the tuned checkpoint."""
    from pipeline.config import RunConfig
    from pipeline.context import RunContext
    from pipeline.runner import run_stage
    from pipeline.steps import IngestStep
    from pipeline.steps.finetune_step import FinetuneStep, tuned_checkpoint_path
    from stages.train import FinetuneConfig

    config = RunConfig(dataset=kind, root=str(root.resolve()), run_dir=str(run_dir))
    config.estimate.features.backend = "syncmatch"  # checkpoint None: the shipped one
    conf = FinetuneConfig() if steps is None else FinetuneConfig(steps=steps, cuda_steps=steps)
    config.estimate.finetune = conf  # what pipeline/config.py's EstimateConfig.finetune will carry
    ctx = RunContext(config)
    run_stage(IngestStep(ctx), ctx.layout)
    report = run_stage(FinetuneStep(ctx, 0), ctx.layout)
    if report.failed:
        raise SystemExit(f"finetune failed: {report.failed}")
    return tuned_checkpoint_path(ctx, 0)


def pairs_for(num_frames: int, gap: int, per_gap: int) -> np.ndarray:
    starts = np.unique(np.linspace(0, num_frames - gap - 1, per_gap).round().astype(int))
    return np.stack([starts, starts + gap], axis=1)


def relative_errors(estimate: np.ndarray, gt_i: np.ndarray, gt_j: np.ndarray) -> tuple[float, float]:
    truth = np.linalg.inv(gt_i) @ gt_j  # cam_i_from_cam_j
    rel = estimate[:3, :3].T @ truth[:3, :3]
    angle = float(np.degrees(np.arccos(np.clip((np.trace(rel) - 1.0) / 2.0, -1.0, 1.0))))
    return angle, float(np.linalg.norm(estimate[:3, 3] - truth[:3, 3]))


def evaluate(frames, pairs: np.ndarray, backend: str, checkpoint: str | None, work: Path) -> list[dict]:  # noqa: ANN001
    import pyarrow as pa

    from manifests import column_to_matrices
    from stages.common.feature_store import FeatureStore
    from stages.common.registration import RegistrationConfig, register_pairs
    from stages.features import FeatureConfig, extract_sequence

    used = np.unique(pairs.reshape(-1))
    position = {int(f): k for k, f in enumerate(used)}
    subset = frames.take(pa.array(used))
    config = FeatureConfig(backend="rootsift") if backend == "rootsift" else FeatureConfig(backend="syncmatch",
                                                                                          checkpoint=checkpoint)
    rows = extract_sequence(subset, work, config)
    # The subset's frames keep their sequence indices; the store is addressed by position in the subset.
    store = FeatureStore.open(work, np.array([r["offset"] for r in rows]), np.array([r["num_keypoints"] for r in rows]))
    local = np.array([[position[int(i)], position[int(j)]] for i, j in pairs])
    regs = register_pairs(store, local, RegistrationConfig(), seed=0)
    gt, _ = column_to_matrices(frames.column("gt_world_from_cam"))
    out = []
    for (i, j), reg in zip(pairs, regs):
        rot, trans = relative_errors(reg.cam_i_from_cam_j, gt[i], gt[j])
        out.append({"i": int(i), "j": int(j), "rot_deg": rot, "trans_m": trans, "accepted": reg.accepted,
                    "inliers": reg.num_inliers})
    return out


def summarise(results: list[dict]) -> dict:
    rot = np.array([r["rot_deg"] for r in results])
    trans = np.array([r["trans_m"] for r in results])
    ok = (rot < ROT_OK) & (trans < TRANS_OK)
    return {"pairs": len(results), "rot_median_deg": float(np.median(rot)), "trans_median_cm": 100 * float(np.median(trans)),
            "success": float(ok.mean()), "accepted": float(np.mean([r["accepted"] for r in results]))}


ADAPTED_SEED = 71000


def _ate_cm(ctx, label: str, sequence: str) -> float:  # noqa: ANN001
    """SE(3) ATE (cm) of the poses ``label`` of ``sequence`` against the frames' ground truth."""
    from manifests import column_to_matrices, read_manifest
    from stages.evaluate.metrics import absolute_trajectory_error

    frames = read_manifest(ctx.layout.frames(sequence), "frames").sort_by("index")
    gt, has = column_to_matrices(frames.column("gt_world_from_cam"))
    poses = read_manifest(ctx.layout.poses(label, sequence), "poses").sort_by("frame_index")
    est, _ = column_to_matrices(poses.column("world_from_cam"))
    ate, _ = absolute_trajectory_error(gt[has, :3, 3], est[has, :3, 3], with_scale=False)
    return 100 * ate


def run_adapted(name: str, root: Path, kind: str, run_dir: Path, pass1: bool, settings: list[str]) -> list[dict]:
    """Pass 0 + the keypoint finetune unit (+ pass 1) on one dataset; -> per-sequence rows (both descriptors)."""
    import json

    from manifests import column_to_matrices, read_manifest, read_metadata
    from pipeline.chain import run_chain
    from pipeline.config import RunConfig, apply_setting
    from pipeline.context import RunContext
    from pipeline.runner import run_stage
    from pipeline.steps import IngestStep
    from pipeline.steps.estimate_steps import estimator_steps
    from pipeline.steps.finetune_step import checkpoints_manifest, finetune_step, pass_context
    from stages.common.registration import register_pairs
    from stages.train.keypoint_descriptor import load_descriptor_checkpoint
    from pipeline.steps.keypoint_finetune_step import KeypointFinetuneStep
    from stages.train.keypoint_finetune import adapted_store, held_aside_pairs

    config = RunConfig(dataset=kind, root=str(root.resolve()), run_dir=str(run_dir))
    for item in settings:
        apply_setting(config.estimate, item)
    ctx = RunContext(config)
    config.save()
    run_stage(IngestStep(ctx), ctx.layout)
    t0 = time.perf_counter()
    run_chain(estimator_steps(ctx, 0), ctx.layout)
    pass0_wall = time.perf_counter() - t0
    t0 = time.perf_counter()
    report = run_stage(finetune_step(ctx, 0), ctx.layout)
    finetune_wall = time.perf_counter() - t0
    if report.failed:
        raise SystemExit(f"{name}: finetune failed: {report.failed}")
    meta = read_metadata(checkpoints_manifest(ctx, "rootsift-pass1"))
    ckpt_row = read_manifest(checkpoints_manifest(ctx, "rootsift-pass1"), "checkpoints").to_pylist()[0]
    model, _ = load_descriptor_checkpoint(ckpt_row["path"])
    step = KeypointFinetuneStep(ctx, 0)
    rows = []
    for sequence in ctx.ingested_sequences():
        if not ctx.layout.poses("rootsift-pass0", sequence).exists():
            continue
        seq = step._load(sequence)
        frames = read_manifest(ctx.layout.frames(sequence), "frames")
        gt, has = column_to_matrices(frames.column("gt_world_from_cam"))
        pairs = held_aside_pairs(seq, step.conf)
        pairs = pairs[has[pairs[:, 0]] & has[pairs[:, 1]]] if len(pairs) else pairs
        registration = config.estimate.match.registration
        for label, store in (("rootsift", seq.store), ("adapted", adapted_store(seq.store, model))):
            regs = register_pairs(store, pairs, registration, seed=0) if len(pairs) else []
            errs = [relative_errors(r.cam_i_from_cam_j, gt[i], gt[j]) for (i, j), r in zip(pairs, regs)]
            rot = np.array([e[0] for e in errs])
            trans = np.array([e[1] for e in errs])
            rows.append({"data": name, "sequence": sequence, "features": label, "pairs": len(pairs),
                         "rot_median_deg": float(np.median(rot)) if len(rot) else float("nan"),
                         "trans_median_cm": 100 * float(np.median(trans)) if len(trans) else float("nan"),
                         "inliers_median": float(np.median([r.num_inliers for r in regs])) if regs else float("nan"),
                         "success": float(np.mean((rot < ROT_OK) & (trans < TRANS_OK))) if len(rot) else float("nan"),
                         "accepted": float(np.mean([r.accepted for r in regs])) if regs else float("nan"),
                         "estimator_s": float(read_metadata(ctx.layout.poses("rootsift-pass0", sequence))["runtime_s"]),
                         "finetune_s": float(meta.get("runtime_s", "nan")), "train_steps": ckpt_row["steps"],
                         "train_s": ckpt_row["train_seconds"]})
    estimator = sum(r["estimator_s"] for r in rows if r["features"] == "rootsift")
    print(f"{name}: pass 0 took {estimator:.0f} s (estimator time, this run: {pass0_wall:.0f} s wall), fine-tuning "
          f"{float(meta.get('runtime_s', 'nan')):.0f} s = {100 * float(meta.get('runtime_s', 'nan')) / max(estimator, 1e-9):.0f}% "
          f"({ckpt_row['steps']} steps; this run: {finetune_wall:.0f} s wall)", flush=True)
    if pass1:
        ctx1 = pass_context(ctx, 1)
        run_chain(estimator_steps(ctx1, 1), ctx1.layout)
        for r in rows:
            q = read_manifest(ctx.layout.quality("rootsift-pass1", r["sequence"]), "quality").to_pylist()[0]
            r["pass1_kept"] = q["poses_from_pass"]
            for label in ("rootsift-pass0", "rootsift-pass1"):
                r[f"ate_{label[-5:]}_cm"] = _ate_cm(ctx, label, r["sequence"])
        print(f"{name}: pass 1 done; poses kept from pass {json.dumps([r.get('pass1_kept') for r in rows[::2]])}; "
              f"SE(3) ATE cm pass 0 -> pass 1: " + ", ".join(f"{r['ate_pass0_cm']:.3f} -> {r['ate_pass1_cm']:.3f}"
                                                            for r in rows[::2]), flush=True)
    return rows


def adapted_main(args: argparse.Namespace) -> None:
    import torch

    from stages.synth import FAMILIES as ALL_FAMILIES
    from stages.synth import family_config, write_sequence

    torch.set_num_threads(args.threads)
    frames_n = args.frames or (24 if args.quick else 90)
    size = (160, 120) if args.quick else (320, 240)
    families = args.families.split(",") if args.families else (
        ["easy", "fast_motion"] if args.quick else [f for f in ALL_FAMILIES if f != "long_loop"])
    work = args.data / "adapted"
    settings = list(args.set or [])
    rows = []
    start = time.perf_counter()
    for k, family in enumerate(families):
        root = work / "data" / family
        write_sequence(root / family, family_config(family, num_frames=frames_n, width=size[0], height=size[1]),
                       ADAPTED_SEED + k)
        rows += run_adapted(family, root, "folder", work / "runs" / family, args.pass1, settings)
    if not args.no_tum:
        if (TUM_SAMPLE / "rgb.txt").is_file():
            rows += run_adapted("tum fr1/rpy", TUM_SAMPLE.parent, "tum", work / "runs" / "tum", args.pass1, settings)
        else:
            print(f"note: {TUM_SAMPLE} not found; TUM rows left out")
    header = ("| data | held-aside pairs | features | rotation median (deg) | translation median (cm) | median inliers | "
              "success (< 5 deg, < 10 cm) | accepted | fine-tuning / estimator time |")
    lines = [header, "|" + " --- |" * 9]
    if args.pass1:
        pass_lines = ["| data | SE(3) ATE pass 0 (cm) | SE(3) ATE pass 1 (cm) | poses kept from pass |", "|---|---|---|---|"]
        pass_lines += [f"| {r['data']} | {r['ate_pass0_cm']:.3f} | {r['ate_pass1_cm']:.3f} | {r['pass1_kept']} |"
                       for r in rows if r["features"] == "rootsift"]
    for r in rows:
        cost = f"{r['finetune_s']:.1f} s / {r['estimator_s']:.1f} s = {100 * r['finetune_s'] / r['estimator_s']:.0f}%"
        lines.append(f"| {r['data']} | {r['pairs']} | {r['features']} | {r['rot_median_deg']:.3f} | {r['trans_median_cm']:.2f} | "
                     f"{r['inliers_median']:.0f} | {100 * r['success']:.0f}% | {100 * r['accepted']:.0f}% | "
                     f"{cost if r['features'] == 'adapted' else ''} |")
    table = "\n".join(lines) + ("\n\n" + "\n".join(pass_lines) if args.pass1 else "")
    print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "features_adapted.md").write_text(table + "\n")
    with open(args.out / "features_adapted.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=sorted({k for r in rows for k in r}))
        writer.writeheader()
        writer.writerows(rows)
    print(f"wrote {args.out / 'features_adapted.md'} and .csv ({time.perf_counter() - start:.0f} s)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--adapted", action="store_true", help="the keypoint fine-tuning benchmark (see above)")
    parser.add_argument("--families", default=None, help="--adapted: comma-separated synthetic families")
    parser.add_argument("--frames", type=int, default=None, help="--adapted: frames per synthetic sequence")
    parser.add_argument("--no-tum", action="store_true", help="--adapted: leave the TUM sample out")
    parser.add_argument("--pass1", action="store_true", help="--adapted: also run pass 1 and report the pass choice")
    parser.add_argument("--set", action="append", help="--adapted: estimate setting KEY=VALUE (as syncpose --set)")
    parser.add_argument("--quick", action="store_true", help="fewer frames and pairs (a smoke run)")
    parser.add_argument("--data", type=Path, default=HERE.parent / "data" / "features_benchmark")
    parser.add_argument("--out", type=Path, default=HERE / "results")
    parser.add_argument("--checkpoint", action="append", default=[], help="NAME=PATH: another checkpoint to compare")
    parser.add_argument("--per-gap", type=int, default=12, help="pairs per gap and sequence")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--finetune", action="store_true", help="add the finetune stage's checkpoint per data group")
    parser.add_argument("--finetune-steps", type=int, default=None, help="override FinetuneConfig.steps")
    args = parser.parse_args()
    if args.adapted:
        adapted_main(args)
        return
    import torch

    from stages.features.learned import SHIPPED_CHECKPOINT

    torch.set_num_threads(args.threads)
    frames_n = 60 if args.quick else 90
    per_gap = 4 if args.quick else args.per_gap
    backends = [("random", "syncmatch", "random"), ("shipped", "syncmatch", str(SHIPPED_CHECKPOINT))]
    backends += [(spec.split("=", 1)[0], "syncmatch", spec.split("=", 1)[1]) for spec in args.checkpoint]
    backends.append(("rootsift", "rootsift", None))
    if not SHIPPED_CHECKPOINT.is_file():
        print(f"note: {SHIPPED_CHECKPOINT} is missing; leaving 'shipped' out")
        backends = [b for b in backends if b[0] != "shipped"]
    datasets = [("synthetic", ingest(p, "folder")) for p in render(args.data, frames_n, FAMILIES)]
    if (TUM_SAMPLE / "rgb.txt").is_file():
        datasets.append(("tum fr1/rpy", ingest(TUM_SAMPLE, "tum")))
    else:
        print(f"note: {TUM_SAMPLE} not found; TUM rows left out")
    tuned: dict[str, str] = {}
    if args.finetune:
        roots = {"synthetic": (args.data, "folder")}
        if any(name == "tum fr1/rpy" for name, _ in datasets):
            roots["tum fr1/rpy"] = (TUM_SAMPLE, "tum")
        for group, (root, kind) in roots.items():
            tuned[group] = str(finetune(root, kind, args.data.parent / "features_benchmark_runs" / group.split()[0],
                                        args.finetune_steps))
            print(f"{group}: fine-tuned checkpoint {tuned[group]}", flush=True)
    rows = []
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for group in dict.fromkeys(name for name, _ in datasets):
            group_backends = list(backends)
            if group in tuned:
                group_backends.insert(-1, ("fine-tuned", "syncmatch", tuned[group]))
            for label, backend, checkpoint in group_backends:
                per_gap_results: dict[int, list[dict]] = {g: [] for g in GAPS}
                for k, (name, frames) in enumerate(d for d in datasets if d[0] == group):
                    pairs = np.concatenate([pairs_for(frames.num_rows, g, per_gap) for g in GAPS])
                    results = evaluate(frames, pairs, backend, checkpoint, Path(tmp) / f"{label}-{group}-{k}".replace("/", "_").replace(" ", "_"))
                    for r in results:
                        per_gap_results[r["j"] - r["i"]].append(r)
                for gap in GAPS:
                    rows.append({"data": group, "gap": gap, "features": label, **summarise(per_gap_results[gap])})
                print(f"{group} / {label}: done ({time.perf_counter() - start:.0f} s)", flush=True)
    header = "| data | frames apart | features | pairs | rotation median (deg) | translation median (cm) | success (< 5 deg, < 10 cm) | accepted |"
    lines = [header, "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r['data']} | {r['gap']} | {r['features']} | {r['pairs']} | {r['rot_median_deg']:.2f} | "
                     f"{r['trans_median_cm']:.1f} | {100 * r['success']:.0f}% | {100 * r['accepted']:.0f}% |")
    table = "\n".join(lines) + ("\n\n" + "\n".join(pass_lines) if args.pass1 else "")
    print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "features.md").write_text(table + "\n")
    with open(args.out / "features.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    print(f"wrote {args.out / 'features.md'} and .csv ({time.perf_counter() - start:.0f} s)")


if __name__ == "__main__":
    main()
