"""A baseline as units: one per sequence, each running the method in its own process (stages.baselines).

Writes ``manifests/poses/<method>-pass0/<seq>.parquet`` (POSES schema, method=<method>, pass 0, only
the frames the method posed; metadata ``fingerprint``, ``runtime_s`` and ``baseline_info``), so export,
evaluate and the methods benchmark treat a baseline exactly like syncpose. Beside it, in
``work/<method>-pass0/<seq>/``, the worker's log and ``run.json`` (status, reason, seconds, counts).

A crash, a hang past ``time_limit_s``, an error or a result posing no frame fails that sequence only,
with its reason; an older poses manifest of the sequence is removed then, so no stale result is scored.
"""

from __future__ import annotations

import json
import logging
from typing import Any

import numpy as np

from manifests import ManifestError, atomic_write_json, matrices_to_column, read_manifest, write_manifest
from stages.baselines import BaselineConfig, BaselineFailure, method_version, run_isolated, unavailable_reason
from stages.common import InputError

from ..context import RunContext, manifest_fingerprint
from ..fingerprint import fingerprint
from ..runner import Stage, Unit, UnitResult, unplannable_unit

log = logging.getLogger("syncpose.pipeline")

PASS = 0


class BaselineStep(Stage):
    """``BaselineStep(ctx, method, config)``: ``method`` is a name of ``stages.baselines.METHODS``
    (colmap, glomap, open3d, orbslam3) or a ``"module:function"`` plug-in."""

    name = "baseline"

    def __init__(self, ctx: RunContext, method: str, config: BaselineConfig | None = None) -> None:
        self.ctx = ctx
        self.method = method
        self.config = config or BaselineConfig()
        self.label = f"{method.replace(':', '.')}-pass{PASS}"
        settings = {k: v for k, v in self.config.to_dict().items() if k != "time_limit_s"}  # a limit changes no result
        self.params = {"method": method, "config": settings, "version": method_version(method)}

    @property
    def unavailable(self) -> str | None:
        """Why the method cannot run here ("skipped: install with ..."), or None."""
        return unavailable_reason(self.method)

    def effective_config(self) -> dict[str, Any]:
        return {**self.params, "time_limit_s": self.config.time_limit_s}

    def plan(self) -> list[Unit]:
        units = []
        for sequence in self.ctx.ingested_sequences():
            try:
                units.append(self._unit(sequence))
            except (ManifestError, InputError, OSError) as exc:
                units.append(unplannable_unit(self.name, sequence, exc, self.label, self.params))
        return units

    def _unit(self, sequence: str) -> Unit:
        layout = self.ctx.layout
        frames_path = layout.frames(sequence)
        fp = fingerprint(self.name, self.params, {"frames": manifest_fingerprint(frames_path)})
        out = layout.poses(self.label, sequence)
        work_dir = layout.work(self.label, sequence)

        def work() -> UnitResult:
            frames = read_manifest(frames_path, "frames")
            run = run_isolated(self.method, frames_path, work_dir / "result.npz", self.config,
                               expected_frames=frames.num_rows)
            record = {"method": self.method, "status": run.status, "reason": run.reason,
                      "seconds": round(run.seconds, 3), "fingerprint": fp,
                      "runtime_s": run.result.runtime_s if run.result else None,
                      "info": run.result.info if run.result else {}, "log": str(run.log_path) if run.log_path else None}
            atomic_write_json(work_dir / "run.json", record)
            if not run.ok:
                raise BaselineFailure(run.log_path or frames_path, f"{self.method}: {run.reason}")
            result = run.result
            posed = result.posed
            order = np.argsort(np.asarray(frames.column("index").to_numpy()), kind="stable")
            index = np.asarray(frames.column("index").to_numpy())[order][posed]
            ts = np.asarray(frames.column("timestamp").to_numpy())[order][posed]
            n = int(posed.sum())
            table = {
                "sequence": [sequence] * n, "frame_index": index.tolist(), "timestamp": ts.tolist(),
                "world_from_cam": matrices_to_column(result.world_from_cam[posed]),
                "method": [self.method] * n, "pass": [PASS] * n, "confidence": [None] * n, "pose_kind": [None] * n,
            }
            write_manifest("poses", table, out, {"fingerprint": fp, "runtime_s": f"{result.runtime_s:.6f}",
                                                 "baseline_info": json.dumps(result.info, default=str)})
            return UnitResult([out], f"{n}/{frames.num_rows} frames posed in {result.runtime_s:.1f} s")

        def on_failure(error: str) -> None:
            out.unlink(missing_ok=True)  # never leave an older result of this sequence to be scored

        return Unit(self.name, sequence, fp, work, qualifier=self.label, params=self.params, on_failure=on_failure)


def read_run_record(ctx: RunContext, label: str, sequence: str) -> dict[str, Any] | None:
    """The ``run.json`` a baseline unit left (status, reason, seconds, info), or None."""
    path = ctx.layout.work(label, sequence) / "run.json"
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
