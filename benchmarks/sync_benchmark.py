"""Synchronization study (SyncMatch supplementary, "Camera Synchronization"): accuracy and runtime.

Compares, on the same synthetic problems in the same run:
  ours   dense repeated squaring of the confidence block matrix (syncmatch.synchronize)
  eig    top-3 eigenvectors for rotations + least-squares translations (Arrigoni / Gojcic et al.)
  chain  naive chaining of adjacent pairwise transforms
  ls     the linear-time block-banded solver (syncmatch.synchronize_sparse) on the same all-pairs input
for rotation-noise and translation-noise sweeps with N in {4, 8, 16, 32, 64}, plus the linear-time
solver's runtime on windowed video graphs up to N = 5,000 frames.

Noise model: every pair i < j gets its own perturbation T_ij <- T_ij * Exp(noise), a random axis with
angle exactly `rot` degrees and a random direction of length exactly `trans` metres. Errors are
mean over views, poses compared in view 0's frame. All confidences are 1.

Writes sync_benchmark.md, sync_accuracy.csv, sync_runtime.csv, sync_sparse_runtime.csv and
sync_benchmark.png into --out (default benchmarks/results/).
"""

from __future__ import annotations

import argparse
import csv
import logging
import math
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

HERE = Path(__file__).resolve().parent
for _path in (HERE, HERE.parent):
    if str(_path) not in sys.path:
        sys.path.insert(0, str(_path))

import torch  # noqa: E402

from sync_data import noisy_pairwise, scene_poses, video_poses  # noqa: E402
from syncmatch.model import make_pairs  # noqa: E402
from syncmatch.geometry import pose_errors  # noqa: E402
from syncmatch.sparse_sync import synchronize_sparse  # noqa: E402
from syncmatch.synchronization import synchronize, synchronize_chain, synchronize_eig  # noqa: E402

logger = logging.getLogger("syncpose.benchmarks.sync")

METHODS = ("ours", "eig", "chain", "ls")

# Supplementary numbers quoted in DESIGN.md section 4 (GPU, authors' setup).
PAPER_RUNTIME_MS = {"ours": {4: 2.8, 16: 17.9, 64: 268.0}, "eig": {4: 4.1, 16: 137.0, 64: 850.0}}
PAPER_TRANS_ERR_CM_AT_15CM = {
    "ours": {4: 5.79, 16: 3.33, 64: 1.66},
    "eig": {4: 5.52, 16: 3.69, 64: 1.66},
    "chain": {4: 9.70, 16: 24.11, 64: 36.60},
}


@dataclass(frozen=True)
class Sizes:
    views: tuple[int, ...]
    rot_noise_deg: tuple[float, ...]
    trans_noise_m: tuple[float, ...]
    trials: int
    timing_repeats: int
    sparse_views: tuple[int, ...]
    sparse_window: int
    dense_long_max: int  # run the dense method on the long-sequence graphs up to this N


FULL = Sizes((4, 8, 16, 32, 64), (0.0, 2.5, 5.0, 10.0, 15.0, 20.0), (0.0, 0.05, 0.10, 0.15, 0.20, 0.25),
             10, 5, (250, 500, 1000, 2000, 5000), 5, 500)
QUICK = Sizes((4, 8, 16, 32, 64), (0.0, 5.0, 15.0), (0.0, 0.05, 0.15), 3, 3, (250, 500, 1000, 2000), 5, 250)


def _run(method: str, n: int, pairs: torch.Tensor, rel: torch.Tensor, conf: torch.Tensor) -> torch.Tensor:
    if method == "ours":
        return synchronize(n, pairs, rel, conf).world_from_cam
    if method == "eig":
        return synchronize_eig(n, pairs, rel, conf)
    if method == "chain":
        return synchronize_chain(n, pairs, rel)
    return synchronize_sparse(n, pairs, rel, conf)


def _timed(fn, device: torch.device, repeats: int) -> float:
    """Best wall time in ms over `repeats` runs after one warm-up (robust to a shared, busy CPU)."""
    fn()
    times = []
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        start = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        times.append((time.perf_counter() - start) * 1e3)
    return min(times)


def _problem(poses: torch.Tensor, pairs: torch.Tensor, rot_deg: float, trans_m: float, g: torch.Generator,
             device: torch.device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Noisy measurements of ``pairs`` with unit confidences, on ``device``. -> (pairs, rel, conf)"""
    rel = noisy_pairwise(poses, pairs, rot_deg, trans_m, g).to(device)
    conf = torch.ones(len(pairs), dtype=torch.float64, device=device)
    return pairs.to(device), rel, conf


def accuracy_sweeps(sizes: Sizes, device: torch.device, seed: int) -> list[dict]:
    rows = []
    sweeps = [("rotation", r, 0.0) for r in sizes.rot_noise_deg] + [("translation", 0.0, t) for t in sizes.trans_noise_m]
    for sweep, rot_deg, trans_m in sweeps:
        for n in sizes.views:
            g = torch.Generator().manual_seed(seed + 1000 * n + int(100 * rot_deg) + int(1000 * trans_m))
            errors = {m: ([], []) for m in METHODS}
            for _ in range(sizes.trials):
                poses = scene_poses(n, g)
                pairs, rel, conf = _problem(poses, make_pairs(n, "all"), rot_deg, trans_m, g, device)
                for method in METHODS:
                    rot, trans = pose_errors(_run(method, n, pairs, rel, conf).cpu(), poses)
                    errors[method][0].append(float(rot.mean()))
                    errors[method][1].append(float(trans.mean()))
            for method, (rot_list, trans_list) in errors.items():
                rows.append({
                    "sweep": sweep, "rot_noise_deg": rot_deg, "trans_noise_cm": 100 * trans_m, "views": n,
                    "method": method, "rot_err_deg": statistics.mean(rot_list),
                    "trans_err_cm": 100 * statistics.mean(trans_list),
                })
    return rows


def runtime_sweep(sizes: Sizes, device: torch.device, seed: int) -> list[dict]:
    rows = []
    for n in sizes.views:
        g = torch.Generator().manual_seed(seed + n)
        poses = scene_poses(n, g)
        pairs, rel, conf = _problem(poses, make_pairs(n, "all"), 5.0, 0.05, g, device)
        for method in METHODS:
            ms = _timed(lambda: _run(method, n, pairs, rel, conf), device, sizes.timing_repeats)
            rows.append({"views": n, "method": method, "ms": ms})
    return rows


def sparse_sweep(sizes: Sizes, device: torch.device, seed: int) -> list[dict]:
    rows = []
    for n in sizes.sparse_views:
        g = torch.Generator().manual_seed(seed + n)
        poses = video_poses(n, g)
        pairs, rel, conf = _problem(poses, make_pairs(n, "window", sizes.sparse_window), 0.5, 0.005, g, device)
        repeats = max(2, sizes.timing_repeats - 2)
        row = {"views": n, "window": sizes.sparse_window, "edges": len(pairs)}
        row["ls_ms"] = _timed(lambda: synchronize_sparse(n, pairs, rel, conf), device, repeats)
        est = synchronize_sparse(n, pairs, rel, conf).cpu()
        row["ls_trans_err_cm"] = 100 * float(pose_errors(est, poses)[1].mean())
        row["chain_trans_err_cm"] = 100 * float(pose_errors(synchronize_chain(n, pairs, rel).cpu(), poses)[1].mean())
        if n <= sizes.dense_long_max:
            start = time.perf_counter()
            dense = synchronize(n, pairs, rel, conf)
            row["dense_ms"] = (time.perf_counter() - start) * 1e3
            row["dense_squarings"] = dense.num_squarings
            row["dense_trans_err_cm"] = 100 * float(pose_errors(dense.world_from_cam.cpu(), poses)[1].mean())
        rows.append(row)
    base = rows[0]["ls_ms"] / rows[0]["views"]
    for row in rows:
        row["ls_ms_per_frame"] = row["ls_ms"] / row["views"]
        row["per_frame_vs_smallest"] = row["ls_ms_per_frame"] / base
    return rows


def _write_csv(path: Path, rows: list[dict]) -> None:
    keys: list[str] = []
    for row in rows:
        keys += [k for k in row if k not in keys]
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=keys)
        writer.writeheader()
        writer.writerows(rows)


def _lookup(rows, **match):
    return [r for r in rows if all(r[k] == v for k, v in match.items())]


def _accuracy_table(rows: list[dict], sweep: str, noise_key: str, metric: str, unit: str) -> list[str]:
    views = sorted({r["views"] for r in rows})
    levels = sorted({r[noise_key] for r in rows if r["sweep"] == sweep})
    lines = [f"| noise ({unit}) | method | " + " | ".join(f"N={n}" for n in views) + " |",
             "|---|---|" + "---|" * len(views)]
    for level in levels:
        for method in METHODS:
            cells = [_lookup(rows, sweep=sweep, views=n, method=method, **{noise_key: level})[0][metric] for n in views]
            lines.append(f"| {level:g} | {method} | " + " | ".join(f"{c:.3f}" for c in cells) + " |")
    return lines


def _plot(path: Path, acc: list[dict], runtime: list[dict], sparse: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    views = sorted({r["views"] for r in acc})
    n_mid = 16 if 16 in views else views[len(views) // 2]
    fig, axes = plt.subplots(1, 4, figsize=(20, 4.5))
    styles = {"ours": "-o", "eig": "--s", "chain": ":^", "ls": "-.x"}
    for method in METHODS:
        rot = sorted(_lookup(acc, sweep="rotation", views=n_mid, method=method), key=lambda r: r["rot_noise_deg"])
        axes[0].plot([r["rot_noise_deg"] for r in rot], [r["rot_err_deg"] for r in rot], styles[method], label=method)
        tr = sorted(_lookup(acc, sweep="translation", views=n_mid, method=method), key=lambda r: r["trans_noise_cm"])
        axes[1].plot([r["trans_noise_cm"] for r in tr], [r["trans_err_cm"] for r in tr], styles[method], label=method)
        rt = sorted(_lookup(runtime, method=method), key=lambda r: r["views"])
        axes[2].plot([r["views"] for r in rt], [r["ms"] for r in rt], styles[method], label=method)
    axes[0].set(title=f"rotation noise sweep (N={n_mid})", xlabel="pairwise rotation noise (deg)", ylabel="rotation error (deg)")
    axes[1].set(title=f"translation noise sweep (N={n_mid})", xlabel="pairwise translation noise (cm)", ylabel="translation error (cm)")
    axes[2].set(title="runtime, all pairs", xlabel="views N", ylabel="ms", xscale="log", yscale="log")
    xs = [r["views"] for r in sparse]
    axes[3].plot(xs, [r["ls_ms"] for r in sparse], "-o", label=f"ls (window {sparse[0]['window']})")
    dense = [r for r in sparse if "dense_ms" in r]
    if dense:
        axes[3].plot([r["views"] for r in dense], [r["dense_ms"] for r in dense], "--s", label="ours (dense)")
    axes[3].plot(xs, [sparse[0]["ls_ms"] * x / xs[0] for x in xs], "k:", label="linear from smallest N")
    axes[3].set(title="long sequences", xlabel="frames N", ylabel="ms", xscale="log", yscale="log")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _loglog_slope(sparse: list[dict]) -> float:
    """Least-squares slope of log(time) against log(N)."""
    xs = [math.log(r["views"]) for r in sparse]
    ys = [math.log(r["ls_ms"]) for r in sparse]
    mx, my = statistics.mean(xs), statistics.mean(ys)
    return sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sum((x - mx) ** 2 for x in xs)


def _shape_notes(acc: list[dict], runtime: list[dict], sparse: list[dict]) -> list[str]:
    """Compare the measured shape with the paper's, in words derived from the numbers."""
    notes = []
    views = sorted({r["views"] for r in acc})
    trans_levels = sorted({r["trans_noise_cm"] for r in acc if r["sweep"] == "translation"})
    level = min(trans_levels, key=lambda x: abs(x - 15.0))
    at = {m: {n: _lookup(acc, sweep="translation", trans_noise_cm=level, views=n, method=m)[0]["trans_err_cm"]
              for n in views} for m in METHODS}
    ours_eig = [at["ours"][n] / at["eig"][n] for n in views if at["eig"][n] > 0]
    notes.append(f"- Translation noise {level:g} cm: ours/eig error ratio {min(ours_eig):.2f}-{max(ours_eig):.2f} over N "
                 f"(paper: 0.90-1.05, i.e. the same). ")
    trend = "decreases" if at["ours"][views[-1]] < at["ours"][views[0]] else "does not decrease"
    notes.append(f"- Ours' error {trend} with N ({at['ours'][views[0]]:.2f} -> {at['ours'][views[-1]]:.2f} cm); paper: "
                 f"5.79 -> 1.66 cm. Chaining grows ({at['chain'][views[0]]:.2f} -> {at['chain'][views[-1]]:.2f} cm; paper "
                 f"9.70 -> 36.60). Absolute values differ because the paper's noise model and scene are not "
                 f"specified (ours: exact-length perturbations, 2 m cube, all pairs, unit confidences).")
    rt = {m: {r["views"]: r["ms"] for r in _lookup(runtime, method=m)} for m in METHODS}
    ratios = {n: rt["eig"][n] / rt["ours"][n] for n in rt["ours"]}
    faster = all(r > 1 for r in ratios.values())
    notes.append("- Runtime eig/ours per N: " + ", ".join(f"N={n}: {r:.2f}x" for n, r in sorted(ratios.items()))
                 + " (paper, GPU: N=4: 1.46x, N=16: 7.65x, N=64: 3.17x). "
                 + ("Ours is faster at every N, as in the paper." if faster else
                    "Unlike the paper, ours is not faster at every N here: on CPU, LAPACK's symmetric eigensolver "
                    "on a 3N x 3N matrix is cheap, while ours squares a 4N x 4N matrix t ~ log2 N times in "
                    "float64 (the paper's eig timings were on GPU, where eigh is comparatively slow)."))
    growth = sparse[-1]["per_frame_vs_smallest"]
    notes.append(f"- Linear-time solver: per-frame time at N={sparse[-1]['views']} is {growth:.2f}x that at "
                 f"N={sparse[0]['views']} (1.0 = exactly linear); log-log slope of time vs N "
                 f"{_loglog_slope(sparse):.2f} (1 = linear, 3 = dense). Beyond the paper, which has no "
                 f"long-sequence solver.")
    dense = [r for r in sparse if "dense_trans_err_cm" in r]
    for r in dense:
        notes.append(f"- Long video graph N={r['views']} (window {r['window']}): dense {r['dense_ms']:.0f} ms "
                     f"({r['dense_squarings']} squarings, {r['dense_trans_err_cm']:.2f} cm) vs ls {r['ls_ms']:.0f} ms "
                     f"({r['ls_trans_err_cm']:.2f} cm), chaining {r['chain_trans_err_cm']:.2f} cm.")
    return notes


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="small sweeps (about a minute on 2 cores)")
    parser.add_argument("--out", type=Path, default=HERE / "results", help="output folder")
    parser.add_argument("--device", default="auto", help="auto (cuda if available), cpu or cuda")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    device = torch.device("cuda" if args.device == "auto" and torch.cuda.is_available() else
                          ("cpu" if args.device == "auto" else args.device))
    if args.threads:
        torch.set_num_threads(args.threads)
    sizes = QUICK if args.quick else FULL
    args.out.mkdir(parents=True, exist_ok=True)
    device_name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"cpu ({torch.get_num_threads()} threads)"
    logger.info("sync benchmark (%s) on %s", "quick" if args.quick else "full", device_name)

    start = time.perf_counter()
    acc = accuracy_sweeps(sizes, device, args.seed)
    runtime = runtime_sweep(sizes, device, args.seed)
    sparse = sparse_sweep(sizes, device, args.seed)
    _write_csv(args.out / "sync_accuracy.csv", acc)
    _write_csv(args.out / "sync_runtime.csv", runtime)
    _write_csv(args.out / "sync_sparse_runtime.csv", sparse)
    _plot(args.out / "sync_benchmark.png", acc, runtime, sparse)

    views = sorted({r["views"] for r in acc})
    rt = {m: {r["views"]: r["ms"] for r in _lookup(runtime, method=m)} for m in METHODS}
    lines = [f"# Synchronization benchmark ({'quick' if args.quick else 'full'})", "",
             f"Device: {device_name}; {sizes.trials} trials per cell; seed {args.seed}; "
             f"{time.perf_counter() - start:.0f} s in all.", "",
             "## Rotation error (deg) under rotation noise", *_accuracy_table(acc, "rotation", "rot_noise_deg", "rot_err_deg", "deg"), "",
             "## Translation error (cm) under translation noise", *_accuracy_table(acc, "translation", "trans_noise_cm", "trans_err_cm", "cm"), "",
             "## Runtime, all pairs (ms, best of repeats)", "| method | " + " | ".join(f"N={n}" for n in views) + " |",
             "|---|" + "---|" * len(views)]
    lines += [f"| {m} | " + " | ".join(f"{rt[m][n]:.2f}" for n in views) + " |" for m in METHODS]
    lines += ["| eig/ours | " + " | ".join(f"{rt['eig'][n] / rt['ours'][n]:.2f}" for n in views) + " |", ""]
    lines += ["## Linear-time solver on video graphs", "| N | edges | ls ms | ms/frame | per-frame vs smallest N | ls err cm | chain err cm | dense ms |",
              "|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['views']} | {r['edges']} | {r['ls_ms']:.1f} | {r['ls_ms_per_frame']:.3f} | {r['per_frame_vs_smallest']:.2f} | "
              f"{r['ls_trans_err_cm']:.2f} | {r['chain_trans_err_cm']:.2f} | {r.get('dense_ms', float('nan')):.0f} |" for r in sparse]
    lines += ["", "## Compared with the paper (supplementary numbers in DESIGN section 4)", *_shape_notes(acc, runtime, sparse), ""]
    level = min({r["trans_noise_cm"] for r in acc if r["sweep"] == "translation"}, key=lambda x: abs(x - 15.0))
    lines += ["| N | ours cm (paper) | eig cm (paper) | chain cm (paper) | ours ms (paper) | eig ms (paper) |", "|---|---|---|---|---|---|"]
    for n in (4, 16, 64):
        if n not in views:
            continue
        cell = lambda m: _lookup(acc, sweep="translation", trans_noise_cm=level, views=n, method=m)[0]["trans_err_cm"]
        lines.append(f"| {n} | {cell('ours'):.2f} ({PAPER_TRANS_ERR_CM_AT_15CM['ours'][n]}) | {cell('eig'):.2f} "
                     f"({PAPER_TRANS_ERR_CM_AT_15CM['eig'][n]}) | {cell('chain'):.2f} ({PAPER_TRANS_ERR_CM_AT_15CM['chain'][n]}) | "
                     f"{rt['ours'][n]:.2f} ({PAPER_RUNTIME_MS['ours'][n]}) | {rt['eig'][n]:.2f} ({PAPER_RUNTIME_MS['eig'][n]}) |")
    report = "\n".join(lines) + "\n"
    (args.out / "sync_benchmark.md").write_text(report)

    print(f"ratios measured in this run ({device_name}):")
    for n in views:
        at = {m: _lookup(acc, sweep="translation", trans_noise_cm=level, views=n, method=m)[0]["trans_err_cm"] for m in METHODS}
        print(f"  N={n:3d}: eig-time/ours-time {rt['eig'][n] / rt['ours'][n]:6.2f}   "
              f"chain-err/ours-err @{level:g}cm {at['chain'] / max(at['ours'], 1e-12):6.2f}   "
              f"ours-err/eig-err {at['ours'] / max(at['eig'], 1e-12):5.2f}")
    for r in sparse:
        print(f"  sparse N={r['views']:5d}: {r['ls_ms']:8.1f} ms, per-frame time vs N={sparse[0]['views']}: {r['per_frame_vs_smallest']:.2f}")
    print(f"  sparse log-log slope of time vs N: {_loglog_slope(sparse):.2f} (1 = linear)")
    print(f"wrote {args.out / 'sync_benchmark.md'} and sync_benchmark.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
