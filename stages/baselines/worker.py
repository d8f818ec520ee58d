"""Worker process of :func:`stages.baselines.isolation.run_isolated`: runs one baseline on one sequence.

    python -m stages.baselines.worker --method colmap --frames frames.parquet --out result.npz --config c.json

Exit codes: 0 result written; 3 the method failed (``BaselineError``); 4 its dependency is missing; 1 any
other error. On a non-zero exit the reason is in ``<out>.error.json``. Native code's console output
(stdout included) goes to stderr, which the parent sends to a log file.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import traceback
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m stages.baselines.worker")
    parser.add_argument("--method", required=True)
    parser.add_argument("--frames", required=True, type=Path)
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--config", type=Path)
    args = parser.parse_args(argv)
    os.dup2(2, 1)  # libraries printing to stdout (ORB-SLAM3, COLMAP) land in the log, not in a pipe
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(asctime)s %(name)s %(levelname)s %(message)s")

    from manifests import read_manifest

    from .isolation import error_path, write_result
    from .registry import resolve_estimator
    from .types import BaselineConfig, BaselineError, MethodUnavailable

    def fail(code: int, message: str, unavailable: bool = False) -> int:
        error_path(args.out).write_text(json.dumps({"message": message, "unavailable": unavailable}), encoding="utf-8")
        print(message, file=sys.stderr)
        return code

    try:
        config = BaselineConfig()
        if args.config:
            config = BaselineConfig.from_dict(json.loads(args.config.read_text(encoding="utf-8")))
        frames = read_manifest(args.frames, "frames")
        estimator = resolve_estimator(args.method)
        result = estimator(frames, config)
        write_result(result, args.out)
    except MethodUnavailable as exc:
        return fail(4, str(exc), unavailable=True)
    except BaselineError as exc:
        return fail(3, str(exc))
    except Exception as exc:  # reported to the parent with its type; the traceback goes to the log
        traceback.print_exc()
        return fail(1, f"{type(exc).__name__}: {exc}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
