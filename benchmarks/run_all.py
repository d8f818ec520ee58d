"""`make benchmark`: run every benchmark in quick mode, side by side, into benchmarks/results/.

Each benchmark prints ratios measured within its own run (never bare times compared across runs).
Pass --full for the full-size sweeps.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
BENCHMARKS = ("sync_benchmark", "render_benchmark", "estimate_benchmark", "accuracy_benchmark")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--full", action="store_true", help="full sizes instead of --quick")
    parser.add_argument("--out", type=Path, default=HERE / "results")
    parser.add_argument("--only", choices=BENCHMARKS, action="append", help="run only these")
    args = parser.parse_args(argv)
    sys.path.insert(0, str(HERE))
    sys.path.insert(0, str(HERE.parent))
    failures = 0
    for name in args.only or BENCHMARKS:
        print(f"\n=== {name} ===", flush=True)
        start = time.perf_counter()
        module = importlib.import_module(name)
        bench_argv = ["--out", str(args.out)] + ([] if args.full else ["--quick"])
        code = module.main(bench_argv) or 0
        failures += code != 0
        print(f"=== {name}: done in {time.perf_counter() - start:.1f} s (exit {code}) ===", flush=True)
    return 1 if failures else 0


if __name__ == "__main__":
    raise SystemExit(main())
