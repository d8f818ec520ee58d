"""The sequential executor: every unit in this process, one after another (the runner's historic behaviour)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from . import Executor

if TYPE_CHECKING:
    from ..runner import Stage, StageReport, Unit
    from ..state import StateStore


class LocalExecutor(Executor):
    name = "local"

    def run_units(self, stage: Stage, units: list[Unit], store: StateStore, report: StageReport) -> None:
        from ..runner import run_units_here

        run_units_here(units, store, report, stage.name)
