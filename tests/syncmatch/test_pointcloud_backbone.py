import io

import pytest
import torch

from syncmatch.backbone import BackboneConfig, ResNetBackbone
from syncmatch.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from syncmatch.confidence import mean_confidence, threshold_confidence
from syncmatch.pointcloud import feature_pointcloud

SMALL = BackboneConfig(stem_width=16, layer_widths=(16, 16, 24, 32), feature_dim=32)


def test_feature_pointcloud_backprojects_cell_centres():
    height, width = 18, 24  # grid 5 x 6 (last row of cells is partial)
    k = torch.tensor([[[20.0, 0.0, 11.5], [0.0, 21.0, 8.5], [0.0, 0.0, 1.0]]])
    depth = torch.full((1, height, width), 2.0)
    depth[0, 2, 2] = 0.0  # cell (0, 0)'s centre pixel is invalid
    depth[0, 6, 10] = 50.0  # cell (1, 2): beyond max depth
    feats = torch.randn(1, 8, 5, 6)
    points, out_feats, valid = feature_pointcloud(feats, depth, k)
    assert points.shape == (1, 30, 3) and out_feats.shape == (1, 30, 8)
    assert not valid[0, 0] and not valid[0, 1 * 6 + 2] and valid.sum() == 28
    # cell (3, 4): centre pixel (row 14, col 18)
    expected = torch.tensor([(18 - 11.5) / 20.0 * 2.0, (14 - 8.5) / 21.0 * 2.0, 2.0])
    assert torch.allclose(points[0, 3 * 6 + 4], expected)
    assert torch.equal(out_feats[0, 3 * 6 + 4], feats[0, :, 3, 4])
    with pytest.raises(ValueError, match="intrinsics"):
        feature_pointcloud(feats, depth, k[0])


def test_backbone_output_stride_normalisation_and_init():
    torch.manual_seed(0)
    model = ResNetBackbone(SMALL)
    assert not any(isinstance(m, torch.nn.MaxPool2d) for m in model.modules())
    bn = [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    assert all(torch.all(m.weight == 1) and torch.all(m.bias == 0) for m in bn)
    out = model(torch.rand(2, 3, 50, 66))
    assert out.shape == (2, 32, 13, 17)
    assert torch.allclose(out.norm(dim=1), torch.ones(2, 13, 17), atol=1e-5)
    with pytest.raises(ValueError, match="B x 3 x H x W"):
        model(torch.rand(3, 50, 66))


def test_checkpoint_roundtrip_rebuilds_model_from_stored_config(tmp_path):
    torch.manual_seed(0)
    model = ResNetBackbone(SMALL).eval()
    images = torch.rand(1, 3, 32, 32)
    buffer = io.BytesIO()
    save_checkpoint(model, buffer, extra={"step": 7})
    buffer.seek(0)
    loaded, extra = load_checkpoint(buffer)
    assert loaded.config == SMALL and extra == {"step": 7}
    assert torch.equal(loaded.eval()(images), model(images))
    path = tmp_path / "ckpt.pt"
    save_checkpoint(model, path)
    assert load_checkpoint(path)[0].config == SMALL
    bad = tmp_path / "bad.pt"
    torch.save({"weights": 1}, bad)
    with pytest.raises(CheckpointError, match="bad.pt"):
        load_checkpoint(bad)


def test_confidence_threshold_spares_adjacent_pairs():
    pairs = torch.tensor([[0, 1], [0, 2], [1, 3], [2, 3]])
    conf = mean_confidence(torch.tensor([[0.3, 0.1], [0.8, 0.6], [0.3, 0.3], [0.05, 0.05]]))
    out = threshold_confidence(conf, pairs, threshold=0.4)
    assert torch.allclose(out, torch.tensor([0.2, (0.7 - 0.4) / 0.6, 0.0, 0.05]))
