"""Runtime of graph synchronization on video graphs: window edges plus random long edges.

Compares, on the same problems in the same run (best of --repeats after a warm-up, CPU):
  splu    syncmatch.synchronize_graph (SuperLU, minimum-degree ordering on A^T + A)
  cg      the same two systems by conjugate gradients with a block-Jacobi preconditioner
          (rtol 1e-10), to justify the direct solver
  banded  syncmatch.synchronize_sparse on the window edges only (it cannot take long edges
          without a bandwidth of N)
  robust  syncmatch.robust_synchronize (default settings) on the graph with long edges
Usage: .venv/bin/python benchmarks/graph_sync_benchmark.py [--views 500 1000 2000] [--window 5] [--long 200]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
for _path in (HERE, HERE.parent):
    if str(_path) not in sys.path:
        sys.path.insert(0, str(_path))

import numpy as np  # noqa: E402
import scipy.sparse as sp  # noqa: E402
import scipy.sparse.linalg as spla  # noqa: E402
import torch  # noqa: E402

from sync_data import noisy_pairwise, video_poses  # noqa: E402
from syncmatch.geometry import pose_errors  # noqa: E402
from syncmatch.graph_sync import (  # noqa: E402
    _rotation_system,
    _scalar_laplacian,
    robust_synchronize,
    synchronize_graph,
)
from syncmatch.model import make_pairs  # noqa: E402
from syncmatch.sparse_sync import synchronize_sparse  # noqa: E402
from syncmatch.synchronization import canonical_edges  # noqa: E402


def video_graph(n: int, window: int, long_edges: int, g: torch.Generator) -> torch.Tensor:
    pairs = make_pairs(n, "window", window)
    a = torch.randint(0, n, (4 * long_edges,), generator=g)
    b = torch.randint(0, n, (4 * long_edges,), generator=g)
    far = (a - b).abs() >= window
    extra = torch.stack([torch.minimum(a, b), torch.maximum(a, b)], 1)[far][:long_edges]
    return torch.cat([pairs, extra])


def cg_systems(n: int, pairs: torch.Tensor, rel: torch.Tensor, conf: torch.Tensor) -> None:
    """The two solves of synchronize_graph by preconditioned CG (rotation projection omitted)."""
    p, t, c = canonical_edges(n, pairs, rel, conf)
    a, b, c = p[:, 0].numpy(), p[:, 1].numpy(), c.numpy()
    matrix, rhs = _rotation_system(n, a, b, c, t[:, :3, :3].numpy())
    blocks = matrix.diagonal().reshape(-1, 3)  # the diagonal blocks are c_j I
    pre = sp.diags(1.0 / blocks.ravel())
    for col in range(3):
        spla.cg(matrix, rhs[:, col], M=pre, rtol=1e-10, maxiter=20 * n)
    lap = _scalar_laplacian(n, a, b, c)
    pre = sp.diags(1.0 / lap.diagonal())
    for col in range(3):
        spla.cg(lap, rhs[: n - 1, col], M=pre, rtol=1e-10, maxiter=20 * n)


def best_ms(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append((time.perf_counter() - start) * 1e3)
    return min(times)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--views", type=int, nargs="+", default=[500, 1000, 2000])
    parser.add_argument("--window", type=int, default=5)
    parser.add_argument("--long", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    print(f"window {args.window}, {args.long} random long edges, best of {args.repeats} (ms)")
    print("    N  edges    splu      cg  banded(window only)  robust  robust/splu  rot err deg  trans err m")
    for n in args.views:
        g = torch.Generator().manual_seed(args.seed + n)
        poses = video_poses(n, g)
        pairs = video_graph(n, args.window, args.long, g)
        rel = noisy_pairwise(poses, pairs, 0.5, 0.01, g)
        conf = torch.ones(len(pairs), dtype=torch.float64)
        window = (pairs[:, 1] - pairs[:, 0]) < args.window
        t_splu = best_ms(lambda: synchronize_graph(n, pairs, rel, conf), args.repeats)
        t_cg = best_ms(lambda: cg_systems(n, pairs, rel, conf), 1)
        t_band = best_ms(lambda: synchronize_sparse(n, pairs[window], rel[window], conf[window]), 1)
        t_rob = best_ms(lambda: robust_synchronize(n, pairs, rel, conf), 1)
        rot, trans = pose_errors(synchronize_graph(n, pairs, rel, conf), poses)
        print(f"{n:5d} {len(pairs):6d} {t_splu:7.1f} {t_cg:7.1f} {t_band:20.1f} {t_rob:7.1f} {t_rob / t_splu:12.1f}"
              f" {float(rot.mean()):12.3f} {float(trans.mean()):12.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
