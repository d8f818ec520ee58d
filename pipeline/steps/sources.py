"""Where poses come from for export and evaluation: ground truth, or a poses manifest label."""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa

from manifests import read_manifest
from stages.export import poses_from_ground_truth

from ..context import RunContext, manifest_fingerprint

GT = "gt"
_LABEL = re.compile(r"^(?P<method>.+)-pass(?P<pass>\d+)$")


@dataclass(frozen=True)
class PoseSource:
    """``label`` is "gt" or a poses label "<method>-pass<k>" under manifests/poses/."""

    label: str

    @property
    def is_ground_truth(self) -> bool:
        return self.label == GT

    @property
    def method(self) -> str:
        match = _LABEL.match(self.label)
        return match["method"] if match else self.label

    @property
    def pass_(self) -> int | None:
        match = _LABEL.match(self.label)
        return int(match["pass"]) if match else None

    def path(self, ctx: RunContext, sequence: str) -> Path:
        """The manifest the poses are read from (frames for ground truth)."""
        return ctx.layout.frames(sequence) if self.is_ground_truth else ctx.layout.poses(self.label, sequence)

    def available(self, ctx: RunContext, sequence: str) -> bool:
        return self.path(ctx, sequence).exists()

    def fingerprint(self, ctx: RunContext, sequence: str) -> str:
        return manifest_fingerprint(self.path(ctx, sequence))

    def load(self, ctx: RunContext, sequence: str, frames: pa.Table) -> pa.Table:
        if self.is_ground_truth:
            return poses_from_ground_truth(frames)
        return read_manifest(self.path(ctx, sequence), "poses")


def pose_labels(ctx: RunContext) -> list[str]:
    """Poses labels present in the run directory, newest pass last."""
    folder = ctx.layout.manifests / "poses"
    if not folder.exists():
        return []
    labels = [p.name for p in folder.iterdir() if p.is_dir() and any(p.glob("*.parquet"))]
    return sorted(labels, key=lambda s: (PoseSource(s).pass_ or 0, s))


def resolve_source(ctx: RunContext, source: str, label: str | None) -> PoseSource:
    """``source`` "gt" or "poses"; for poses, ``label`` or else the newest label present."""
    if source == GT:
        return PoseSource(GT)
    labels = pose_labels(ctx)
    if label:
        if label not in labels:
            raise FileNotFoundError(
                f"{ctx.layout.manifests / 'poses' / label}: no such poses label; "
                f"available: {', '.join(labels) if labels else 'none (use --source gt for ground truth)'}"
            )
        return PoseSource(label)
    if not labels:
        raise FileNotFoundError(
            f"{ctx.layout.manifests / 'poses'}: no estimated poses in this run directory "
            "(no pose estimator is installed yet); use --source gt for the ground truth, or "
            "`syncpose evaluate --trajectory FILE` to score another tool's trajectory"
        )
    return PoseSource(labels[-1])
