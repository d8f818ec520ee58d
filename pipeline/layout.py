"""Where everything of one run lives inside its run directory.

    <run-dir>/config.json                         effective configuration of the latest command
    <run-dir>/logs/syncpose-<time>.log            one log file per command
    <run-dir>/manifests/sequences.parquet         every discovered sequence, ok or failed
    <run-dir>/manifests/sequences/<seq>.parquet   the per-sequence rows it is gathered from
    <run-dir>/manifests/frames/<seq>.parquet
    <run-dir>/manifests/features/<label>/<seq>.parquet   label = <backend>-pass<k>
    <run-dir>/manifests/pairs/<label>/<step>/<seq>.parquet  step = match | sync
    <run-dir>/manifests/sync/<label>/<seq>.parquet      synchronized poses (before refinement)
    <run-dir>/manifests/quality/<label>/<seq>.parquet   the estimator's own verdict
    <run-dir>/manifests/poses/<method>-pass<k>/<seq>.parquet
    <run-dir>/artifacts/features/<label>/<seq>/         feature store (binary arrays)
    <run-dir>/artifacts/matches/<label>/<step>/<seq>.i32  inlier matches of the pairs
    <run-dir>/manifests/evaluations/<label>/<seq>.parquet
    <run-dir>/reports/<label>.parquet|.md         gathered evaluation table and its summary
    <run-dir>/reports/<label>/<seq>.png           picture of each evaluated sequence
    <run-dir>/exports/<source>/<format>/...       default export folders
    <run-dir>/work/<label>/<seq>/                 a baseline's scratch: its result, log and run record
    <run-dir>/state/<unit-id>.json                completion records, written last
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


def safe_name(name: str) -> str:
    """A label usable as one path component (sequence names come from user folders)."""
    if not name or name in (".", "..") or "/" in name or "\\" in name or "\0" in name:
        raise ValueError(f"{name!r} cannot be used as a file name")
    return name


@dataclass(frozen=True)
class RunLayout:
    root: Path

    @property
    def config(self) -> Path:
        return self.root / "config.json"

    @property
    def logs(self) -> Path:
        return self.root / "logs"

    @property
    def manifests(self) -> Path:
        return self.root / "manifests"

    @property
    def sequences(self) -> Path:
        return self.manifests / "sequences.parquet"

    def sequence_row(self, sequence: str) -> Path:
        return self.manifests / "sequences" / f"{safe_name(sequence)}.parquet"

    def frames(self, sequence: str) -> Path:
        return self.manifests / "frames" / f"{safe_name(sequence)}.parquet"

    def poses_dir(self, label: str) -> Path:
        return self.manifests / "poses" / safe_name(label)

    def poses(self, label: str, sequence: str) -> Path:
        return self.poses_dir(label) / f"{safe_name(sequence)}.parquet"

    def features(self, label: str, sequence: str) -> Path:
        return self.manifests / "features" / safe_name(label) / f"{safe_name(sequence)}.parquet"

    def feature_store(self, label: str, sequence: str) -> Path:
        return self.root / "artifacts" / "features" / safe_name(label) / safe_name(sequence)

    def pairs(self, label: str, step: str, sequence: str) -> Path:
        return self.manifests / "pairs" / safe_name(label) / safe_name(step) / f"{safe_name(sequence)}.parquet"

    def matches(self, label: str, step: str, sequence: str) -> Path:
        return self.root / "artifacts" / "matches" / safe_name(label) / safe_name(step) / f"{safe_name(sequence)}.i32"

    def sync_poses(self, label: str, sequence: str) -> Path:
        return self.manifests / "sync" / safe_name(label) / f"{safe_name(sequence)}.parquet"

    def quality(self, label: str, sequence: str) -> Path:
        return self.manifests / "quality" / safe_name(label) / f"{safe_name(sequence)}.parquet"

    def evaluation(self, label: str, sequence: str) -> Path:
        return self.manifests / "evaluations" / safe_name(label) / f"{safe_name(sequence)}.parquet"

    def report(self, label: str, suffix: str) -> Path:
        return self.root / "reports" / f"{safe_name(label)}{suffix}"

    def plot(self, label: str, sequence: str) -> Path:
        return self.root / "reports" / safe_name(label) / f"{safe_name(sequence)}.png"

    def export_dir(self, source: str, fmt: str) -> Path:
        return self.root / "exports" / safe_name(source) / safe_name(fmt)

    def work(self, label: str, sequence: str) -> Path:
        return self.root / "work" / safe_name(label) / safe_name(sequence)

    @property
    def state(self) -> Path:
        return self.root / "state"
