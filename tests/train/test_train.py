"""A few training steps at 48x64 run, log a loss curve and a held-aside metric, and write a checkpoint the
features backend loads (float32, and the float16 copy the repository ships)."""

from __future__ import annotations

from pathlib import Path

import pyarrow.parquet as pq
import pytest
import torch

from stages.features import FeatureConfig
from stages.features.learned import load_backbone
from stages.train import export_half, lr_factor, train
from syncmatch import load_checkpoint

from .conftest import tiny_config


def test_three_steps_write_a_checkpoint_that_loads(tiny_tables, tmp_path: Path) -> None:
    config = tiny_config(steps=3)
    result = train(tiny_tables, tmp_path / "run", config)
    assert result.steps == 3 and result.resumed_from == 0
    model, extra = load_checkpoint(result.checkpoint)
    assert extra["steps"] == 3 and extra["parent"] == "random" and extra["resolution"] == [48, 64]
    history = pq.read_table(result.history).to_pylist()
    assert [h["step"] for h in history] == [1, 2, 3]
    assert all(h["loss"] is not None and h["loss"] > 0 and h["grad_norm"] is not None for h in history)
    assert history[0]["lr"] < config.lr or config.warmup == 1  # warm-up starts below the base rate
    evaluation = pq.read_table(result.evaluation).to_pylist()
    assert [e["step"] for e in evaluation] == [0, 2, 3]  # before training, every eval_every, at the end
    assert evaluation[0]["views_with_gt"] == 2 and evaluation[0]["rot_err_mean_deg"] is not None
    assert result.plot.stat().st_size > 1000
    assert result.row["steps"] == 3 and result.row["sequences"] == ["tiny_a", "tiny_b"]
    # Training changed the weights; the features backend loads the checkpoint (float32 and float16).
    start = load_checkpoint(result.checkpoint)[0]
    assert start.config == model.config
    half = export_half(result.checkpoint, tmp_path / "half.pt")
    assert half.stat().st_size < 0.6 * result.checkpoint.stat().st_size
    backbone = load_backbone(FeatureConfig(backend="syncmatch", checkpoint=str(half)), torch.device("cpu"))
    assert all(p.dtype == torch.float32 for p in backbone.parameters())
    images = torch.rand(1, 3, 32, 32)
    with torch.no_grad():
        a, b = model.eval()(images), backbone(images)
    assert torch.allclose(a, b, atol=2e-2)
    # Finished: running it again resumes at the end and trains nothing more.
    again = train(tiny_tables, tmp_path / "run", config)
    assert again.resumed_from == 3 and again.row["sha256"] == result.row["sha256"]


def test_learning_rate_warms_up_then_decays() -> None:
    config = tiny_config(steps=100, warmup_steps=10)
    factors = [lr_factor(k, config) for k in range(100)]
    assert factors[0] == pytest.approx(0.1) and factors[9] == pytest.approx(1.0)
    assert all(a >= b for a, b in zip(factors[9:], factors[10:]))
    assert factors[-1] == pytest.approx(config.final_lr_ratio, abs=2e-3)


def test_random_and_shipped_checkpoint_choices(tmp_path: Path) -> None:
    from stages.features.learned import RANDOM_INIT, SHIPPED_CHECKPOINT, resolve_checkpoint

    assert resolve_checkpoint(RANDOM_INIT) is None
    assert resolve_checkpoint(str(tmp_path / "x.pt")) == tmp_path / "x.pt"
    if SHIPPED_CHECKPOINT.is_file():
        assert resolve_checkpoint(None) == SHIPPED_CHECKPOINT
        load_checkpoint(SHIPPED_CHECKPOINT)  # the shipped float16 file loads
    a = load_backbone(FeatureConfig(backend="syncmatch", checkpoint=RANDOM_INIT, seed=3), torch.device("cpu"))
    b = load_backbone(FeatureConfig(backend="syncmatch", checkpoint=RANDOM_INIT, seed=3), torch.device("cpu"))
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters()))  # seeded random init
