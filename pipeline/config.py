"""Typed configuration: dataset presets and the effective configuration of a run.

The effective configuration is saved as ``<run-dir>/config.json`` so that later commands on the same run
directory (export, evaluate, status) use the dataset and settings the run was made with.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from manifests import atomic_write_json
from stages.baselines import BaselineConfig
from stages.evaluate import EvaluateConfig
from stages.features import FeatureConfig
from stages.ingest import DownloadConfig, IngestConfig
from stages.match import MatchStageConfig
from stages.refine.pass_choice import PassChoiceConfig
from stages.refine.quality import QualityConfig
from stages.refine.config import RefineConfig
from stages.sync import SyncStageConfig
from stages.train import FinetuneConfig, KeypointFinetuneConfig

from .fingerprint import to_plain
from .layout import RunLayout

T = TypeVar("T")


class DatasetName(str, enum.Enum):
    """The dataset presets: where the data comes from and which reader ingests it."""

    eth3d = "eth3d"
    tum = "tum"
    demo = "demo"
    folder = "folder"


@dataclass(frozen=True)
class DatasetPreset:
    name: str
    reader_kind: str  # the `dataset` argument of stages.ingest (eth3d, tum, demo, folder)
    default_root: str | None  # None: the user must pass --root
    download: bool  # fetch the ETH3D archives when sequences are missing
    synthesize: bool  # render the synthetic demo sequences when missing
    description: str


PRESETS: dict[DatasetName, DatasetPreset] = {
    DatasetName.eth3d: DatasetPreset(
        "eth3d", "eth3d", "data/eth3d", download=True, synthesize=False,
        description="ETH3D SLAM benchmark (downloaded on first use)",
    ),
    DatasetName.tum: DatasetPreset(
        "tum", "tum", None, download=False, synthesize=False,
        description="TUM RGB-D sequences already on disk (folder of rgbd_dataset_freiburg* folders, or one)",
    ),
    DatasetName.demo: DatasetPreset(
        "demo", "demo", "data/demo", download=False, synthesize=True,
        description="embedded synthetic demo dataset (rendered on first use, exact ground truth)",
    ),
    DatasetName.folder: DatasetPreset(
        "folder", "folder", None, download=False, synthesize=False,
        description="your own sequences in ETH3D SLAM layout",
    ),
}


@dataclass
class EstimateConfig:
    """Settings of the estimator stages (features -> match -> sync -> refine) and the quality verdict."""

    features: FeatureConfig = field(default_factory=FeatureConfig)
    match: MatchStageConfig = field(default_factory=MatchStageConfig)
    sync: SyncStageConfig = field(default_factory=SyncStageConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    quality: QualityConfig = field(default_factory=QualityConfig)
    pass_choice: PassChoiceConfig = field(default_factory=PassChoiceConfig)
    finetune: FinetuneConfig = field(default_factory=FinetuneConfig)
    keypoint_finetune: KeypointFinetuneConfig = field(default_factory=KeypointFinetuneConfig)  # rootsift backend


@dataclass
class RunConfig:
    """Everything a run depends on besides the data itself."""

    dataset: str
    root: str
    run_dir: str
    sequences: list[str] | None = None
    seed: int = 0
    ingest: IngestConfig = field(default_factory=IngestConfig)
    download: DownloadConfig = field(default_factory=DownloadConfig)
    evaluate: EvaluateConfig = field(default_factory=EvaluateConfig)
    estimate: EstimateConfig = field(default_factory=EstimateConfig)
    baselines: BaselineConfig = field(default_factory=BaselineConfig)

    @property
    def preset(self) -> DatasetPreset:
        return PRESETS[DatasetName(self.dataset)]

    @property
    def layout(self) -> RunLayout:
        return RunLayout(Path(self.run_dir))

    def save(self) -> Path:
        return atomic_write_json(self.layout.config, to_plain(self))

    @classmethod
    def load(cls, run_dir: Path) -> RunConfig:
        path = RunLayout(run_dir).config
        if not path.exists():
            raise FileNotFoundError(f"{path}: no run configuration; run `syncpose ingest` on this run directory first")
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except ValueError as exc:
            raise ValueError(f"{path}: not valid JSON ({exc})") from exc
        config = from_plain(cls, data)
        config.run_dir = str(run_dir)
        return config


def from_plain(cls: type[T], data: Any) -> T:
    """Rebuild a (nested) dataclass from the plain data :func:`to_plain` produced; unknown keys are errors."""
    if not isinstance(data, dict):
        raise ValueError(f"expected an object for {cls.__name__}, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = set(data) - names
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown settings {sorted(unknown)}")
    kwargs = {key: _coerce(hints[key], value) for key, value in data.items()}
    return cls(**kwargs)


def _coerce(hint: Any, value: Any) -> Any:
    if value is None:
        return None
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        options = [a for a in typing.get_args(hint) if a is not type(None)]
        return _coerce(options[0], value) if len(options) == 1 else value
    if dataclasses.is_dataclass(hint):
        return from_plain(hint, value)  # type: ignore[arg-type]
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        return hint(value)
    if origin is tuple:
        return tuple(value)
    if hint is Path:
        return Path(value)
    return value


def apply_setting(root: Any, item: str) -> None:
    """Set one nested dataclass field from ``"a.b.c=value"`` (value as JSON, else a plain string)."""
    key, sep, raw = item.partition("=")
    if not sep or not key:
        raise ValueError("expected KEY=VALUE, e.g. match.candidates.window=6")
    names = key.split(".")
    chain = [root]  # the dataclasses along the path; chain[k] holds field names[k]
    for part in names[:-1]:
        if not dataclasses.is_dataclass(chain[-1]) or not hasattr(chain[-1], part):
            raise ValueError(f"unknown setting {key!r}")
        chain.append(getattr(chain[-1], part))
    target, name = chain[-1], names[-1]
    if not dataclasses.is_dataclass(target) or name not in {f.name for f in dataclasses.fields(target)}:
        raise ValueError(f"unknown setting {key!r}")
    try:
        value = json.loads(raw)
    except ValueError:
        value = raw
    hint = typing.get_type_hints(type(target))[name]
    if dataclasses.is_dataclass(getattr(target, name)):
        raise ValueError(f"{key!r} is a group of settings; set one of its fields")
    value = _coerce(hint, value)
    for holder, field_name in reversed(list(zip(chain, names))):
        if not type(holder).__dataclass_params__.frozen:
            setattr(holder, field_name, value)
            if hasattr(holder, "__post_init__"):
                holder.__post_init__()
            return
        value = dataclasses.replace(holder, **{field_name: value})  # a frozen group: a changed copy
    raise ValueError(f"{key!r} cannot be set: every group on its path is frozen")
