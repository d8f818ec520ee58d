"""BaselineStep (one unit per sequence, isolated, resumable) and the methods benchmark on a tiny run."""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from manifests import read_manifest, read_metadata, write_manifest
from pipeline.config import RunConfig
from pipeline.context import RunContext
from pipeline.runner import run_stage
from pipeline.steps import BaselineStep, IngestStep
from stages.baselines import BaselineConfig, registry
from stages.export import poses_from_ground_truth
from stages.synth import family_config, write_sequences

ROOT = Path(__file__).resolve().parents[2]
SEGFAULT = "tests.baselines.faulty:segfault"


@pytest.fixture(scope="module")
def run_ctx(tmp_path_factory) -> RunContext:
    base = tmp_path_factory.mktemp("run")
    write_sequences(base / "data", 1, family_config("easy", num_frames=12, width=160, height=120, fps=6.0), seed=3)
    config = RunConfig(dataset="folder", root=str(base / "data"), run_dir=str(base / "run"))
    config.save()
    ctx = RunContext(config)
    report = run_stage(IngestStep(ctx), ctx.layout)
    assert not report.failed
    return ctx


def _config() -> BaselineConfig:
    return BaselineConfig(num_threads=1, time_limit_s=120)


def test_baseline_step_writes_poses_and_resumes(run_ctx: RunContext) -> None:
    step = BaselineStep(run_ctx, "open3d", _config())
    assert step.label == "open3d-pass0" and step.unavailable is None
    report = run_stage(step, run_ctx.layout)
    assert report.written == ["baseline/open3d-pass0/synth_00"] and not report.failed
    path = run_ctx.layout.poses("open3d-pass0", "synth_00")
    poses = read_manifest(path, "poses")
    assert poses.num_rows == 12
    assert set(poses.column("method").to_pylist()) == {"open3d"} and set(poses.column("pass").to_pylist()) == {0}
    meta = read_metadata(path)
    assert float(meta["runtime_s"]) > 0 and meta["fingerprint"]
    assert json.loads(meta["baseline_info"])["tracking_losses"] == 0
    again = run_stage(BaselineStep(run_ctx, "open3d", _config()), run_ctx.layout)
    assert again.skipped == ["baseline/open3d-pass0/synth_00"] and not again.written


def test_a_crashing_method_fails_its_sequence_only(run_ctx: RunContext) -> None:
    step = BaselineStep(run_ctx, SEGFAULT, _config())
    stale = run_ctx.layout.poses(step.label, "synth_00")
    write_manifest("poses", read_manifest(run_ctx.layout.poses("open3d-pass0", "synth_00"), "poses"), stale,
                   {"fingerprint": "older"})
    report = run_stage(step, run_ctx.layout)
    (error,) = report.failed.values()
    assert "crashed: killed by SIGSEGV" in error
    assert not stale.exists()  # an older result is never left to be scored


def test_methods_benchmark_writes_its_three_outputs(run_ctx: RunContext, monkeypatch) -> None:
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    import methods_benchmark

    # syncpose is read from the run's poses: here the ground truth stands in for it.
    frames = read_manifest(run_ctx.layout.frames("synth_00"), "frames")
    write_manifest("poses", poses_from_ground_truth(frames), run_ctx.layout.poses("syncpose-pass0", "synth_00"),
                   {"fingerprint": "gt-as-syncpose", "runtime_s": "2.0"})
    real = registry.importlib.util.find_spec
    monkeypatch.setattr(registry.importlib.util, "find_spec",
                        lambda name, *a: None if name == "pyorbslam3" else real(name, *a))
    result = methods_benchmark.run_benchmark(Path(run_ctx.config.run_dir),
                                             ["syncpose", "open3d", SEGFAULT, "orbslam3"], _config())
    outputs = result["outputs"]
    rows = pq.read_table(outputs["rows"]).to_pylist()
    by_method = {r["method"]: r for r in rows}
    assert set(by_method) == {"syncpose", "open3d", SEGFAULT}
    assert by_method["syncpose"]["success"] and by_method["syncpose"]["ate_se3_cm"] < 1e-6
    assert by_method["open3d"]["success"] and by_method["open3d"]["num_posed"] == 12
    assert by_method["open3d"]["rot_err_mean_deg"] is not None and by_method["open3d"]["trivial_ate_cm"] > 1
    assert not by_method[SEGFAULT]["success"] and "SIGSEGV" in by_method[SEGFAULT]["failure"]
    totals = {t["method"]: t for t in pq.read_table(outputs["totals"]).to_pylist()}
    assert totals["open3d"]["successes"] == 1 and totals["open3d"]["auc_8cm"] > 6
    assert totals[SEGFAULT]["successes"] == 0 and totals[SEGFAULT]["failures"] == 1
    assert totals["syncpose"]["runtime_s"] == pytest.approx(2.0)
    assert totals["syncpose"]["frames_per_s"] == pytest.approx(6.0)
    md = outputs["markdown"].read_text(encoding="utf-8")
    assert "orbslam3: skipped: install with pip install syncpose[orbslam3]" in md
    assert "![cumulative SE(3) ATE](methods_cumulative.png)" in md
    assert outputs["plot"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # Every evaluation has its picture, linked from the report of its label.
    assert run_ctx.layout.plot("open3d-pass0", "synth_00").exists()
    assert "[png](open3d-pass0/synth_00.png)" in run_ctx.layout.report("open3d-pass0", ".md").read_text()


def test_methods_benchmark_on_a_process_pool_gives_the_same_rows(run_ctx: RunContext, monkeypatch) -> None:
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    import methods_benchmark

    from pipeline.executors.pool import ProcessPool

    run_dir = Path(run_ctx.config.run_dir)
    timing = ("runtime_s", "frames_per_s")
    first = methods_benchmark.run_benchmark(run_dir, ["open3d"], _config(), out=run_dir / "reports" / "m1")
    with ProcessPool(2) as pool:
        second = methods_benchmark.run_benchmark(run_dir, ["open3d"], _config(), out=run_dir / "reports" / "m2",
                                                 force=True, executor=pool)
    assert len(second["rows"]) == len(first["rows"]) == 1 and second["rows"][0]["success"]
    for key, value in first["rows"][0].items():  # Open3D's own threads leave differences of ~1e-14
        if key not in timing:
            got = second["rows"][0][key]
            assert got == pytest.approx(value, rel=1e-9) if isinstance(value, float) else got == value, key
