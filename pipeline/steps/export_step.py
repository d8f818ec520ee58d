"""Export as units: one per (sequence, format, pose source)."""

from __future__ import annotations

import logging
from pathlib import Path

from manifests import ManifestError, read_manifest, read_metadata
from stages.common import InputError
from stages.export import ExportFormat, MeshConfig

from ..context import RunContext, manifest_fingerprint
from ..fingerprint import fingerprint
from ..runner import Stage, Unit, UnitResult, remove_stale_temporaries, unplannable_unit
from .sources import PoseSource

log = logging.getLogger("syncpose.pipeline")


class ExportStep(Stage):
    name = "export"

    def __init__(self, ctx: RunContext, fmt: ExportFormat, source: PoseSource, out_dir: Path | None = None,
                 voxel: float | None = None, skip_unfusable: bool = False) -> None:
        """``skip_unfusable`` (annotate): a mesh of a sequence whose every pose is interpolated is skipped with
        a warning instead of failing its unit (asked for explicitly, ``export --format mesh`` fails it)."""
        self.ctx = ctx
        self.fmt = ExportFormat(fmt)
        self.source = source
        self.out_dir = (out_dir or ctx.layout.export_dir(source.label, self.fmt.value)).resolve()
        self.params = {"format": self.fmt.value, "source": source.label, "out": str(self.out_dir)}
        self.mesh = None
        if self.fmt is ExportFormat.MESH:  # ValueError naming the voxel size when it is not > 0
            self.mesh = MeshConfig() if voxel is None else MeshConfig(voxel_size=voxel)
            self.params["mesh"] = {"voxel_size": self.mesh.voxel_size, "depth_max_m": self.mesh.depth_max_m,
                                   "max_blocks": self.mesh.max_blocks}
        if self.fmt is ExportFormat.RERUN:
            self.params["seed"] = ctx.config.seed
        self.skip_unfusable = skip_unfusable and self.fmt is ExportFormat.MESH

    def prepare(self) -> None:
        """An --out folder outside the run directory gets the leftovers of a killed export removed too."""
        removed = remove_stale_temporaries(self.out_dir)
        if removed:
            log.info("%s: removed %d temporary files left by an interrupted export", self.out_dir, removed)

    def plan(self) -> list[Unit]:
        units = []
        names = self.ctx.ingested_sequences(with_ground_truth=self.source.is_ground_truth)
        if self.source.is_ground_truth:
            skipped = sorted(set(self.ctx.ingested_sequences()) - set(names))
            if skipped:
                log.info("no ground truth to export for %s (withheld, e.g. a test split)", ", ".join(skipped))
        for sequence in names:
            if not self.source.available(self.ctx, sequence):
                log.warning("%s: no %s poses; not exported", sequence, self.source.label)
                continue
            if self.skip_unfusable and self._all_interpolated(sequence):
                log.warning("Skipping the mesh of %s: every one of its %s poses is interpolated (%s)", sequence,
                            self.source.label, self.source.path(self.ctx, sequence))
                continue
            try:
                units.append(self._unit(sequence))
            except (ManifestError, InputError, OSError) as exc:
                units.append(unplannable_unit(self.name, sequence, exc, self.qualifier, self.params))
        return units

    def _all_interpolated(self, sequence: str) -> bool:
        if self.source.is_ground_truth:
            return False
        try:
            poses = read_manifest(self.source.path(self.ctx, sequence), "poses")
        except ManifestError:
            return False  # the unit reports it
        kinds = poses.column("pose_kind").to_pylist() if "pose_kind" in poses.column_names else []
        return bool(kinds) and all(k == "interpolated" for k in kinds)

    @property
    def qualifier(self) -> str:
        return f"{self.source.label}-{self.fmt.value}"

    def _unit(self, sequence: str) -> Unit:
        layout = self.ctx.layout
        inputs = {"frames": manifest_fingerprint(layout.frames(sequence)),
                  "poses": self.source.fingerprint(self.ctx, sequence)}
        fp = fingerprint(self.name, self.params, inputs)

        def work() -> UnitResult:
            from stages.export.export import export_sequence  # pycolmap, OpenCV: in the unit, not the driver

            frames = read_manifest(layout.frames(sequence), "frames")
            poses = self.source.load(self.ctx, sequence, frames)
            if poses.num_rows == 0:
                raise InputError(self.source.path(self.ctx, sequence), f"no {self.source.label} poses to export")
            runtime = None
            if not self.source.is_ground_truth:
                value = read_metadata(self.source.path(self.ctx, sequence)).get("runtime_s")
                runtime = float(value) if value is not None else None
            written = export_sequence(self.fmt, frames, poses, self.out_dir, runtime_s=runtime, mesh=self.mesh,
                                      seed=self.ctx.config.seed)
            return UnitResult(list(written), f"{poses.num_rows} poses -> {self.fmt.value}")

        return Unit(self.name, sequence, fp, work, qualifier=self.qualifier, params=self.params)
