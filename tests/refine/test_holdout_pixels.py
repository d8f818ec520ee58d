"""The pixel-only held-aside check: triangulated from pixels, blind to the depth's bias, sharp on poses."""

from __future__ import annotations

import numpy as np

from stages.refine import split_holdout
from stages.refine.holdout import holdout_triangulation_error

from .test_bundle import make_scene, perturb, run


def test_pixel_check_follows_pose_quality_and_ignores_depth_bias() -> None:
    scene = make_scene(n=30, seed=9)
    kept, held = split_holdout(scene.tracks, fraction=0.15, seed=0)
    score = lambda poses: holdout_triangulation_error(poses, scene.intrinsics, held, scene.pixels)  # noqa: E731
    perturbed = perturb(scene.world_from_cam, seed=9)
    refined = run(scene, perturbed, tracks=kept)
    truth, bad, better = score(scene.world_from_cam), score(perturbed), score(refined)
    assert truth < 1.0 and bad > 3 * truth, (truth, bad)
    assert better < 0.5 * bad and better < 1.3 * truth, (truth, bad, better)
    biased = make_scene(n=30, seed=9, depth_bias=0.05)  # same pixels, depth 5% long: the check does not move
    kept_b, held_b = split_holdout(biased.tracks, fraction=0.15, seed=0)
    assert abs(holdout_triangulation_error(biased.world_from_cam, biased.intrinsics, held_b, biased.pixels) - truth) < 0.05
    nothing = held.select(np.zeros(held.num_tracks, bool))
    assert np.isnan(holdout_triangulation_error(scene.world_from_cam, scene.intrinsics, nothing, scene.pixels))
