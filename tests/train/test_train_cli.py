"""``syncpose train``: ingests --data into a scratch run under --out, trains, writes the checkpoint and its
manifest; resuming with other settings is refused (exit 2, naming the state file)."""

from __future__ import annotations

from pathlib import Path

import torch
import typer
from typer.testing import CliRunner

from manifests import read_manifest
from pipeline.train_cli import parse_resolution, parse_spacing, register
from syncmatch import load_checkpoint


def _app() -> typer.Typer:
    app = typer.Typer()
    register(app)

    @app.callback()
    def main() -> None:
        """test app"""

    return app


def test_train_command_runs_and_refuses_a_mismatched_resume(tiny_root: Path, tmp_path: Path) -> None:
    assert parse_resolution("120x160") == (120, 160) and parse_spacing("1-8") == (1, 8) and parse_spacing("3") == (3, 3)
    out = tmp_path / "ckpt"
    args = ["train", "--data", str(tiny_root), "--out", str(out), "--steps", "2", "--resolution", "48x64",
            "--views", "3", "--batch", "1", "--spacing", "1-2", "--eval-clips", "1", "--threads", "1", "--half"]
    threads = torch.get_num_threads()
    try:
        result = CliRunner().invoke(_app(), args)
        assert result.exit_code == 0, result.output
        row = read_manifest(out / "checkpoints.parquet", "checkpoints").to_pylist()[0]
        assert row["steps"] == 2 and row["sequences"] == ["tiny_a", "tiny_b"] and Path(row["path"]).is_file()
        assert load_checkpoint(out / "checkpoint_fp16.pt")[1]["weights_dtype"] == "float16"
        assert (out / "data" / "manifests" / "frames" / "tiny_a.parquet").is_file()
        other = CliRunner().invoke(_app(), [*args[:-5], "--views", "2", "--eval-clips", "1", "--threads", "1"])
        assert other.exit_code == 2 and "state.pt: made with other settings" in other.output
        bad = CliRunner().invoke(_app(), [*args, "--init", str(tmp_path / "nope.pt")])
        assert bad.exit_code == 2 and "nope.pt: --init is not a file" in bad.output
    finally:
        torch.set_num_threads(threads)
