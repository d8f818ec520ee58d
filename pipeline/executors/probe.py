"""A stage of no-op units, for measuring what an executor costs per unit (benchmarks/executor_benchmark.py)."""

from __future__ import annotations

from ..context import RunContext
from ..runner import Stage, Unit, UnitResult


class NoopStage(Stage):
    name = "noop"

    def __init__(self, ctx: RunContext, count: int, tag: str = "") -> None:
        self.ctx = ctx
        self.count = count
        self.tag = tag

    def plan(self) -> list[Unit]:
        def work() -> UnitResult:
            return UnitResult([], "nothing")

        return [Unit(self.name, f"u{k:05d}", f"noop-{self.tag}", work, qualifier=self.tag or None)
                for k in range(self.count)]
