import pytest
import torch

from syncmatch.backbone import BackboneConfig
from syncmatch.geometry import pose_errors
from syncmatch.model import MultiviewConfig, MultiviewModel, PairMode, SyncMethod, make_pairs
from syncmatch.ransac import RansacConfig

from .synthetic_views import make_clip

SMALL = BackboneConfig(stem_width=32, layer_widths=(32, 32, 48, 64), feature_dim=64)


@pytest.fixture(scope="module")
def clip():
    data = make_clip(num_views=6, height=120, width=160, seed=0)
    return (torch.from_numpy(data.images), torch.from_numpy(data.depth),
            torch.from_numpy(data.intrinsics).float(), torch.from_numpy(data.world_from_cam))


def test_make_pairs_modes():
    assert make_pairs(4, PairMode.ALL).tolist() == [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]
    assert make_pairs(4, "adjacent").tolist() == [[0, 1], [1, 2], [2, 3]]
    assert make_pairs(5, PairMode.WINDOW, window=3).tolist() == [[0, 1], [0, 2], [1, 2], [1, 3], [2, 3], [2, 4], [3, 4]]
    with pytest.raises(ValueError, match="window"):
        make_pairs(5, PairMode.WINDOW, window=1)


def test_multiview_model_registers_synthetic_clip_with_random_features(clip):
    images, depth, intrinsics, truth = clip
    torch.manual_seed(0)
    model = MultiviewModel(MultiviewConfig(backbone=SMALL)).eval()
    out = model(images, depth, intrinsics, generator=torch.Generator().manual_seed(0))
    assert len(out.steps) == 2  # initial + one GART step (lambda = 10)
    assert out.world_from_cam.shape == (6, 4, 4)
    rot, trans = pose_errors(out.world_from_cam, truth)
    assert rot.max() < 1.5 and trans.max() < 0.05  # degrees, metres
    first = out.steps[0]
    assert first.cam_i_from_cam_j.shape == (15, 4, 4) and first.confidence.shape == (15,)
    assert first.correspondences.weights.shape == (15, 500)
    assert torch.isfinite(out.loss) and out.loss > 0
    # End-to-end differentiable: the loss reaches the backbone.
    out.loss.backward()
    grads = [p.grad for p in model.backbone.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    assert sum(float(g.abs().sum()) for g in grads) > 0


def test_multiview_model_sparse_sync_and_adjacent_pairs(clip):
    images, depth, intrinsics, truth = clip
    torch.manual_seed(0)
    config = MultiviewConfig(
        backbone=SMALL, pair_mode=PairMode.WINDOW, window=3, sync_method=SyncMethod.SPARSE,
        ransac=RansacConfig(num_hypotheses=256, second_round_hypotheses=256), gart_schedule=(10.0, 10.0),
    )
    with torch.no_grad():
        out = MultiviewModel(config).eval()(images[:4], depth[:4], intrinsics[:4], torch.Generator().manual_seed(1))
    assert len(out.steps) == 3 and out.steps[0].cam_i_from_cam_j.shape == (5, 4, 4)
    rot, trans = pose_errors(out.world_from_cam, truth[:4])
    assert rot.max() < 2.0 and trans.max() < 0.06
