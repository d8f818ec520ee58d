"""Bad checkpoint files are refused with a message that names the file and says what is wrong."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from stages.common import InputError
from stages.features import FeatureConfig
from stages.features.learned import load_backbone
from stages.train import TrainStateError, load_state, save_state
from syncmatch import BackboneConfig, CheckpointError, ResNetBackbone, load_checkpoint, save_checkpoint
from syncmatch.checkpoint import backbone_payload

SMALL = BackboneConfig(stem_width=16, layer_widths=(16, 16, 24, 32), feature_dim=32)


@pytest.fixture(scope="module")
def good(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("ckpt") / "good.pt"
    torch.manual_seed(0)
    save_checkpoint(ResNetBackbone(SMALL), path)
    return path


def _write(path: Path, payload) -> Path:
    torch.save(payload, path)
    return path


def test_bad_backbone_checkpoints_name_the_file(good: Path, tmp_path: Path) -> None:
    payload = torch.load(good, weights_only=True)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    other_arch = dict(payload, config=BackboneConfig().to_dict())  # default widths, SMALL weights
    unknown_key = dict(payload, config={**payload["config"], "attention_heads": 4})
    nan = dict(payload, state_dict={**payload["state_dict"]})
    nan["state_dict"]["stem.0.weight"] = torch.full_like(nan["state_dict"]["stem.0.weight"], float("nan"))
    (tmp_path / "folder.pt").mkdir()
    (tmp_path / "empty.pt").write_bytes(b"")
    cases = {
        truncated: "truncated or corrupt",
        _write(tmp_path / "arch.pt", other_arch): "another architecture.*of another shape",
        _write(tmp_path / "unknown.pt", unknown_key): "does not know.*attention_heads",
        _write(tmp_path / "newer.pt", dict(payload, version=99)): "version 99 is newer.*upgrade syncpose",
        _write(tmp_path / "older.pt", dict(payload, version=0)): "version 0 is older",
        _write(tmp_path / "bare.pt", payload["state_dict"]): "no format tag",
        _write(tmp_path / "state.pt", {"format": "syncpose.train.state", "version": 1}): "syncpose.train.state",
        _write(tmp_path / "nan.pt", nan): "NaN",
        tmp_path / "missing.pt": "does not exist",
        tmp_path / "folder.pt": "is a folder",
        tmp_path / "empty.pt": "is empty",
    }
    for path, problem in cases.items():
        with pytest.raises(CheckpointError, match=rf"^{path}: .*{problem}"):
            load_checkpoint(path)
        # The features backend reports the same as an input error of that file.
        with pytest.raises(InputError, match=rf"^{path}: .*{problem}"):
            load_backbone(FeatureConfig(backend="syncmatch", checkpoint=str(path)), torch.device("cpu"))
    assert load_checkpoint(good)[0].config == SMALL


def test_half_precision_checkpoint_loads_as_float32(tmp_path: Path) -> None:
    torch.manual_seed(1)
    model = ResNetBackbone(SMALL)
    path = _write(tmp_path / "half.pt", backbone_payload(model, half=True))
    loaded, extra = load_checkpoint(path)
    assert extra["weights_dtype"] == "float16"
    assert all(p.dtype == torch.float32 for p in loaded.parameters())
    ref = dict(model.state_dict())
    for key, value in loaded.state_dict().items():
        assert torch.allclose(value.float(), ref[key].float(), rtol=1e-3, atol=1e-4), key


def test_bad_training_states_name_the_file(tmp_path: Path) -> None:
    good = save_state(tmp_path / "good.pt", {"step": 1, "model": {}, "optimizer": {}, "scheduler": {}, "rng": {},
                                             "history": [], "run_fingerprint": "x"})
    assert load_state(good)["step"] == 1
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[:100])
    newer = _write(tmp_path / "newer.pt", {**torch.load(good, weights_only=True), "version": 7})
    backbone = tmp_path / "backbone.pt"
    save_checkpoint(ResNetBackbone(SMALL), backbone)
    for path, problem in {truncated: "truncated or corrupt", newer: "version 7 is newer",
                          backbone: "not a syncpose training state", tmp_path / "none.pt": "does not exist"}.items():
        with pytest.raises(TrainStateError, match=rf"^{path}: .*{problem}"):
            load_state(path)
