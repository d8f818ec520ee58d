"""The depth maps as a witness for long pairs: a right transform is verified, one that puts the frames at the
wrong place is rejected with its reason, a transform under which the frames do not see each other says
nothing, and short pairs are not checked."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from manifests import column_to_matrices
from stages.common.errors import InputError
from stages.common.registration import PairRegistration
from stages.sync.depth_witness import DEPTH_REJECTION, DepthWitness, witness_long_pairs


def _reg(i: int, j: int, cam_i_from_cam_j: np.ndarray) -> PairRegistration:
    return PairRegistration(i, j, cam_i_from_cam_j, num_matches=40, num_inliers=30, inlier_ratio=0.75,
                            residual_m=0.01, confidence=0.4, accepted=True, reason=None)


def test_right_pairs_are_verified_and_pairs_at_the_wrong_place_rejected(easy_frames: pa.Table) -> None:
    rows = easy_frames.to_pylist()
    truth, _ = column_to_matrices(easy_frames.column("gt_world_from_cam"))
    right = np.linalg.inv(truth[2]) @ truth[12]
    shifted = right.copy()
    shifted[1, 3] += 0.35  # the same view 35 cm lower: what repeated structure registers
    away = right @ np.diag([-1.0, 1.0, -1.0, 1.0])  # frame 12 turned round: nothing in view of frame 2
    short = np.linalg.inv(truth[3]) @ truth[5]
    short[1, 3] += 0.35
    regs = [_reg(2, 12, right), _reg(2, 12, shifted), _reg(2, 12, away), _reg(3, 5, short)]
    witness = DepthWitness(rows)
    assert witness.agreement(2, 12, right) > 0.95
    assert witness.agreement(2, 12, shifted) < 0.9
    assert witness.agreement(2, 12, away) is None
    checked, verified = witness_long_pairs(regs, witness, min_span=4, min_agreement=0.9)
    assert verified.tolist() == [True, False, False, False]
    assert [r.accepted for r in checked] == [True, False, True, True]
    assert checked[1].reason.startswith(DEPTH_REJECTION) and "90% needed" in checked[1].reason
    assert checked[0] is regs[0] and checked[3] is regs[3]  # short pairs are left to the short cycles


def test_a_missing_depth_map_is_named(easy_frames: pa.Table, tmp_path) -> None:
    rows = easy_frames.to_pylist()
    rows[12] = dict(rows[12], depth_path=str(tmp_path / "gone.png"))
    with pytest.raises(InputError, match="gone.png"):
        DepthWitness(rows).agreement(2, 12, np.eye(4))


def test_the_witness_remembers_a_pair_and_transform(easy_frames: pa.Table, monkeypatch) -> None:
    truth, _ = column_to_matrices(easy_frames.column("gt_world_from_cam"))
    witness = DepthWitness(easy_frames.to_pylist(), cache_mib=0.0)
    right = np.linalg.inv(truth[0]) @ truth[9]
    first = witness.agreement(0, 9, right)
    calls = []
    monkeypatch.setattr(witness, "_share", lambda *args: calls.append(args) or 0.0)
    assert witness.agreement(0, 9, right) == first and not calls
    assert witness.agreement(0, 9, right.copy()) == first and not calls
    moved = right.copy()
    moved[0, 3] += 0.01
    assert witness.agreement(0, 9, moved) == 0.0 and len(calls) == 2  # a new transform is checked again


def test_the_share_is_the_dense_depth_check_of_the_quality_verdict(easy_frames: pa.Table) -> None:
    from stages.common.rgbd import Camera, load_depth
    from stages.refine.consistency import warped_depths

    rows = easy_frames.to_pylist()
    truth, _ = column_to_matrices(easy_frames.column("gt_world_from_cam"))
    witness = DepthWitness(rows)
    for i, j, shift in ((1, 9, 0.0), (4, 14, 0.2), (9, 1, -0.1)):
        cam_i_from_cam_j = np.linalg.inv(truth[i]) @ truth[j]
        cam_i_from_cam_j[1, 3] += shift
        predicted, measured = warped_depths(load_depth(rows[i]), load_depth(rows[j]), Camera.from_row(rows[i]),
                                            cam_i_from_cam_j, samples=1500)
        expected = float((np.abs(predicted - measured) < 0.06 * measured + 0.02).mean())
        assert witness._share(i, j, cam_i_from_cam_j) == pytest.approx(expected, abs=1e-12)


def test_a_noisy_sensor_lowers_the_bar_with_its_own_short_pairs(easy_frames: pa.Table) -> None:
    from stages.sync.depth_witness import agreement_threshold

    rows = easy_frames.to_pylist()
    truth, _ = column_to_matrices(easy_frames.column("gt_world_from_cam"))
    short = [_reg(i, i + 1, np.linalg.inv(truth[i]) @ truth[i + 1]) for i in range(0, 14, 2)]
    threshold, reference = agreement_threshold(short, DepthWitness(rows), max_span=4, ceiling=0.9, margin=0.05)
    assert threshold == 0.9 and reference > 0.95  # clean depth: the ceiling
    rng = np.random.default_rng(0)
    witness = DepthWitness(rows)
    for k in range(len(rows)):  # a poor sensor: a tenth of the depth pixels a quarter too far
        depth = witness._frame(k).depth
        depth[rng.random(depth.shape) < 0.1] *= 1.25
    threshold, reference = agreement_threshold(short, witness, max_span=4, ceiling=0.9, margin=0.05)
    assert reference < 0.9 and threshold == pytest.approx(reference - 0.05)
    assert agreement_threshold([], witness, 4, 0.9, 0.05) == (0.9, None)
