"""Toy per-sequence stages for the chain tests (module level, so pool workers can build them again).

Stage ``k`` of sequence ``s`` writes ``<run>/toy/<k>/<s>.json`` with its start and end times and the
upstream content; it sleeps ``delay[s]`` seconds and fails for sequences listed in ``fail``."""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path

from manifests.io import atomic_write_json
from pipeline.context import RunContext
from pipeline.runner import Stage, Unit, UnitResult

SEQUENCES = ("seq_a", "seq_b", "seq_c")


class ToyStage(Stage):
    def __init__(self, ctx: RunContext, k: int, delay: dict[str, float] | None = None,
                 fail: tuple[str, ...] = ()) -> None:
        self.ctx, self.k, self.delay, self.fail = ctx, k, dict(delay or {}), fail
        self.name = f"toy{k}"

    def path(self, k: int, sequence: str) -> Path:
        return Path(self.ctx.config.run_dir) / "toy" / str(k) / f"{sequence}.json"

    def plan(self) -> list[Unit]:
        return [u for s in SEQUENCES for u in self.plan_sequence(s)]

    def plan_sequence(self, sequence: str) -> list[Unit]:
        upstream = self.path(self.k - 1, sequence)
        if self.k > 0 and not upstream.exists():
            return []  # its upstream unit failed or has not run: nothing to plan
        text = json.loads(upstream.read_text())["chain"] if self.k > 0 else sequence
        fp = hashlib.sha256(f"{self.k}:{text}".encode()).hexdigest()[:16]

        def work() -> UnitResult:
            start = time.time()
            time.sleep(self.delay.get(sequence, 0.0))
            if sequence in self.fail:
                raise ValueError(f"{sequence} is broken at stage {self.k}")
            out = atomic_write_json(self.path(self.k, sequence),
                                    {"chain": f"{text}>{self.k}", "start": start, "end": time.time()})
            return UnitResult([out])

        return [Unit(self.name, sequence, fp, work)]
