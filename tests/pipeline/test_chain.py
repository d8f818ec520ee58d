"""Chained stages: a sequence's next stage starts as soon as its own previous unit is done, on the sequential
executor (one sequence through the whole chain before the next) and on a pool of 2 (the fast sequences'
later stages run while a slow sequence is still in the first stage); failures stop only their sequence;
a rerun skips everything."""

from __future__ import annotations

import json
from pathlib import Path

from pipeline.chain import run_chain
from pipeline.config import RunConfig
from pipeline.context import RunContext
from pipeline.executors.local import LocalExecutor
from pipeline.executors.pool import ProcessPool

from .chain_stages import SEQUENCES, ToyStage


def _ctx(tmp_path: Path) -> RunContext:
    return RunContext(RunConfig(dataset="folder", root=str(tmp_path / "data"), run_dir=str(tmp_path / "run")))


def _times(ctx: RunContext, k: int, sequence: str) -> dict:
    return json.loads((Path(ctx.config.run_dir) / "toy" / str(k) / f"{sequence}.json").read_text())


def test_sequential_chain_runs_each_sequence_through_every_stage_in_turn(tmp_path: Path) -> None:
    ctx = _ctx(tmp_path)
    stages = [ToyStage(ctx, k) for k in range(3)]
    reports = run_chain(stages, ctx.layout, executor=LocalExecutor())
    assert [r.line() for r in reports] == [f"toy{k}: 3 written, 0 skipped, 0 failed" for k in range(3)]
    assert reports[0].written == [f"toy0/{s}" for s in SEQUENCES]  # plan order, whatever the run order
    order = sorted(((_times(ctx, k, s)["start"], k, s) for k in range(3) for s in SEQUENCES))
    assert [(k, s) for _, k, s in order] == [(k, s) for s in SEQUENCES for k in range(3)]
    assert _times(ctx, 2, "seq_b")["chain"] == "seq_b>0>1>2"
    again = run_chain([ToyStage(ctx, k) for k in range(3)], ctx.layout, executor=LocalExecutor())
    assert [len(r.skipped) for r in again] == [3, 3, 3] and not any(r.written for r in again)


def test_a_failed_unit_stops_its_sequence_only(tmp_path: Path) -> None:
    ctx = _ctx(tmp_path)
    stages = [ToyStage(ctx, 0), ToyStage(ctx, 1, fail=("seq_b",)), ToyStage(ctx, 2)]
    reports = run_chain(stages, ctx.layout)
    assert list(reports[1].failed) == ["toy1/seq_b"] and "broken at stage 1" in reports[1].failed["toy1/seq_b"]
    assert reports[2].written == ["toy2/seq_a", "toy2/seq_c"]


def test_pool_starts_a_sequences_next_stage_while_another_is_still_in_the_first(tmp_path: Path) -> None:
    ctx = _ctx(tmp_path)
    stages = [ToyStage(ctx, 0, delay={"seq_a": 3.0}), ToyStage(ctx, 1), ToyStage(ctx, 2)]
    with ProcessPool(2) as pool:
        reports = run_chain(stages, ctx.layout, executor=pool)
    assert all(not r.failed and len(r.written) == 3 for r in reports)
    slow_first_stage_end = _times(ctx, 0, "seq_a")["end"]
    for s in ("seq_b", "seq_c"):
        assert _times(ctx, 2, s)["end"] < slow_first_stage_end, f"{s} waited for seq_a's first stage"


def test_an_emptied_output_folder_makes_its_unit_run_again(tmp_path: Path) -> None:
    from pipeline.state import DONE, StateStore, UnitRecord

    ctx = _ctx(tmp_path)
    store = StateStore(ctx.layout)
    folder = ctx.layout.root / "artifacts" / "store"
    folder.mkdir(parents=True)
    record = UnitRecord(unit="x/seq", stage="x", sequence="seq", status=DONE, fingerprint="f",
                        outputs=[store.relative(folder)])
    assert not store.outputs_exist(record), "an empty folder is not an output"
    (folder / "data.bin").write_bytes(b"1")
    assert store.outputs_exist(record)
