"""The bundle adjustment's per-observation reprojection errors, and the refine stage's second bundle adjustment
without the observations they show to be wrong (``refine.outlier_px``)."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

from stages.refine import BundleConfig, bundle_adjust
from stages.refine.config import RefineConfig
from stages.refine import refine as refine_module
from stages.refine.refine import _without_outliers

from .test_bundle import ate_rmse, make_scene, perturb


def _scene_with_outliers(seed: int = 2):
    """A room scene whose keypoints are trusted to 0.3 px with a Cauchy loss (the refine stage's bundle), where 25%
    of the observations lag: each is moved back by 15-30% of its track's image motion since the previous frame
    (wrong associations with a feature nearer where the point was, which pull the cameras towards less motion;
    the robust loss down-weights them but does not silence them)."""
    scene = make_scene(n=30, seed=seed, pixel_noise=0.3)
    rng = np.random.default_rng(seed + 10)
    t = scene.tracks
    order = np.lexsort((t.frame, t.track))
    row = scene.offsets[t.frame[order]] + t.keypoint[order]
    follows = (t.track[order][1:] == t.track[order][:-1]) & (t.frame[order][1:] == t.frame[order][:-1] + 1)
    lag = np.flatnonzero(follows & (rng.random(len(follows)) < 0.25))
    motion = scene.uv[row[lag + 1]] - scene.uv[row[lag]]
    scene.uv[row[lag + 1]] -= motion * rng.uniform(0.15, 0.3, (len(lag), 1))
    wrong = np.zeros(len(scene.uv), dtype=bool)
    wrong[row[lag + 1]] = True
    return scene, wrong


def _config() -> RefineConfig:
    return RefineConfig(bundle=BundleConfig(window=200, overlap=50, loss="cauchy", pixel_sigma=0.3, loss_scale=1.0,
                                            max_iterations=8), outlier_px=1.0,
                        outlier_median_ratio=0.0)


def _first_adjustment():
    """The scene with lagging observations, its perturbed (synchronized) poses, the test's settings and the bundle
    adjustment of every track from those poses."""
    scene, wrong = _scene_with_outliers()
    start = perturb(scene.world_from_cam, seed=3, deg=(0.2, 0.4), cm=(0.5, 1.0))
    config = _config()
    first = bundle_adjust(start, scene.intrinsics, scene.tracks, scene.pixels, scene.depths, config=config.bundle)
    return scene, wrong, start, config, first


def test_reprojection_errors_single_out_the_wrong_observations() -> None:
    scene, wrong, _, _, result = _first_adjustment()
    error = result.pixel_error_px
    assert error.shape == (len(scene.tracks),)
    moved = wrong[scene.offsets[scene.tracks.frame] + scene.tracks.keypoint]
    used = np.isfinite(error)
    assert used.mean() > 0.95
    assert np.median(error[used & moved]) > 2.0, np.median(error[used & moved])
    assert np.percentile(error[used & ~moved], 95) < 1.0, np.percentile(error[used & ~moved], 95)


def test_a_second_bundle_adjustment_without_them_is_more_accurate() -> None:
    scene, _, _, config, first = _first_adjustment()
    second, kept = _without_outliers(first, scene.intrinsics, scene.tracks, scene.pixels, scene.depths, None, config)
    assert second is not first and second.num_observations < first.num_observations
    assert len(kept) < len(scene.tracks) and second.num_observations <= len(kept)
    before, _ = ate_rmse(first.world_from_cam, scene.world_from_cam)
    after, _ = ate_rmse(second.world_from_cam, scene.world_from_cam)
    assert after < 0.9 * before, (before, after)
    # nothing beyond the threshold: the first result is returned as it is
    clean = make_scene(n=30, seed=4, pixel_noise=0.1)
    plain = bundle_adjust(clean.world_from_cam, clean.intrinsics, clean.tracks, clean.pixels, clean.depths,
                          config=config.bundle)
    again, kept = _without_outliers(plain, clean.intrinsics, clean.tracks, clean.pixels, clean.depths, None, config)
    assert again is plain and kept is clean.tracks


def test_the_threshold_follows_the_median_error() -> None:
    """With ``outlier_median_ratio`` the threshold is at least that many times the median reprojection error: a
    sequence whose keypoints are all less precise keeps them (here: 2.5 px of noise against a 1 px threshold)."""
    scene = make_scene(n=20, seed=6, pixel_noise=2.5)
    config = _config()
    result = bundle_adjust(scene.world_from_cam, scene.intrinsics, scene.tracks, scene.pixels, scene.depths,
                           config=config.bundle)
    assert _without_outliers(result, scene.intrinsics, scene.tracks, scene.pixels, scene.depths, None,
                             config)[0] is not result  # the pixels alone: most of the observations go
    relative = dataclasses.replace(config, outlier_median_ratio=6.0)
    assert _without_outliers(result, scene.intrinsics, scene.tracks, scene.pixels, scene.depths, None,
                             relative)[0] is result


def test_the_kept_tracks_make_a_better_start_for_the_other_candidates() -> None:
    """What the shared-error and joint candidates get with ``refine.filtered_tracks_everywhere``: the tracks the
    filter kept. A bundle adjustment of those from the synchronized (perturbed) poses, as those candidates start,
    is more accurate than one of all the tracks."""
    scene, _, start, config, every = _first_adjustment()  # every track, from the perturbed poses
    _, kept = _without_outliers(every, scene.intrinsics, scene.tracks, scene.pixels, scene.depths, None, config)
    filtered = bundle_adjust(start, scene.intrinsics, kept, scene.pixels, scene.depths, config=config.bundle)
    assert ate_rmse(filtered.world_from_cam, scene.world_from_cam)[0] < 0.9 * ate_rmse(every.world_from_cam,
                                                                                      scene.world_from_cam)[0]


@pytest.mark.parametrize("everywhere", [True, False])
def test_refine_sequence_hands_the_kept_tracks_to_the_joint_candidate(monkeypatch, everywhere: bool) -> None:
    scene, _ = _scene_with_outliers()
    t = scene.tracks
    order = np.lexsort((t.frame, t.track))
    frame, keypoint, track = t.frame[order], t.keypoint[order], t.track[order]
    step = np.flatnonzero((track[1:] == track[:-1]) & (frame[1:] == frame[:-1] + 1))
    pair_frames = np.stack([np.arange(len(scene.world_from_cam) - 1), np.arange(1, len(scene.world_from_cam))], 1)
    pair_matches = [np.stack([keypoint[step[frame[step] == f]], keypoint[step[frame[step] == f] + 1]], 1)
                    for f in pair_frames[:, 0]]
    store = SimpleNamespace(offsets=scene.offsets, keypoints=scene.uv,
                            points=np.stack([np.zeros_like(scene.z), np.zeros_like(scene.z), scene.z], 1))
    seen = {}

    def joint_candidate(sparse, world_from_cam, timestamps, intrinsics, registered, train, *rest):  # noqa: ANN001, ANN202
        seen["train"] = train
        return sparse

    monkeypatch.setattr(refine_module, "_joint_candidate", joint_candidate)
    config = dataclasses.replace(_config(), odometry_enabled=False, rolling_shutter=False,
                                 filtered_tracks_everywhere=everywhere)
    n = len(scene.world_from_cam)
    start = perturb(scene.world_from_cam, seed=3, deg=(0.2, 0.4), cm=(0.5, 1.0))
    refine_module.refine_sequence(store, np.arange(n) / 30.0, scene.intrinsics, start, np.ones(n, bool), pair_frames,
                                  pair_matches, config, frames=[{} for _ in range(n)])
    train = seen["train"]
    tracks = refine_module.build_tracks(pair_frames, pair_matches)
    held_out_share = 1.0 - len(train) / len(tracks)
    if everywhere:  # the filter's share (lagging observations) on top of the held-aside tracks
        assert held_out_share > config.holdout_fraction + 0.05, held_out_share
    else:
        assert held_out_share < config.holdout_fraction + 0.05, held_out_share


def test_the_second_adjustment_can_take_fewer_iterations() -> None:
    scene, _, _, config, first = _first_adjustment()
    full, _ = _without_outliers(first, scene.intrinsics, scene.tracks, scene.pixels, scene.depths, None, config)
    short, _ = _without_outliers(first, scene.intrinsics, scene.tracks, scene.pixels, scene.depths, None,
                                 dataclasses.replace(config, outlier_iterations=2))
    assert short.iterations <= 2 * short.num_windows < full.iterations
    error_full, _ = ate_rmse(full.world_from_cam, scene.world_from_cam)
    error_short, _ = ate_rmse(short.world_from_cam, scene.world_from_cam)
    assert error_short < ate_rmse(first.world_from_cam, scene.world_from_cam)[0]  # still better than before it
    assert error_short < 1.5 * error_full, (error_short, error_full)
