"""Helpers for the pipeline tests: a small ETH3D-layout dataset and an in-process CLI runner."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
from typer.testing import CliRunner

from manifests import read_manifest
from pipeline.cli import app
from tests.ingest.fake_eth3d import write_eth3d_sequence

REPO = Path(__file__).resolve().parents[2]


def make_dataset(root: Path, names: tuple[str, ...] = ("seq_a", "seq_b", "seq_c"), bad: str | None = None) -> Path:
    """ETH3D-layout sequences under ``root``; ``bad`` gets an 8-bit depth image in its second frame."""
    for k, name in enumerate(names):
        write_eth3d_sequence(root, name, num_frames=5 + k, t0=1000.0 + 10 * k)
    if bad is not None:
        break_depth(root / bad)
    return root


def break_depth(folder: Path) -> Path:
    depth = sorted((folder / "depth").glob("*.png"))[1]
    cv2.imwrite(str(depth), np.zeros((24, 32), np.uint8))
    return depth


def fix_depth(folder: Path) -> None:
    depth = sorted((folder / "depth").glob("*.png"))[1]
    cv2.imwrite(str(depth), np.full((24, 32), 5000, np.uint16))


def cli(*args: str | Path) -> tuple[int, str]:
    """Run the syncpose CLI in-process; returns (exit code, combined output)."""
    result = CliRunner().invoke(app, [str(a) for a in args], catch_exceptions=False)
    return result.exit_code, result.output


def cli_subprocess(*args: str | Path, env: dict[str, str] | None = None, timeout: float = 120) -> subprocess.CompletedProcess:
    """Run the CLI as a separate process (for SIGKILL tests)."""
    full_env = dict(os.environ, PYTHONPATH=str(REPO), **(env or {}))
    return subprocess.run(
        [sys.executable, "-m", "pipeline.cli", *map(str, args)],
        cwd=REPO, env=full_env, capture_output=True, text=True, timeout=timeout,
    )


def manifest_tables(run_dir: Path) -> dict[str, pa.Table]:
    """Every manifest of a run directory by relative path, metadata dropped for comparison."""
    kinds = {"sequences": "sequences", "frames": "frames", "poses": "poses", "evaluations": "evaluations",
             "features": "features", "pairs": "pairs", "sync": "poses", "quality": "quality",
             "checkpoints": "checkpoints"}
    tables = {}
    for path in sorted((run_dir / "manifests").rglob("*.parquet")) + sorted((run_dir / "reports").rglob("*.parquet")):
        rel = path.relative_to(run_dir).as_posix()
        kind = "evaluations" if rel.startswith("reports/") else kinds[path.relative_to(run_dir / "manifests").parts[0].removesuffix(".parquet")]
        tables[rel] = read_manifest(path, kind).replace_schema_metadata(None)
    return tables
