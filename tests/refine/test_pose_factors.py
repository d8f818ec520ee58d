"""Relative-pose factors in the bundle adjustment, and the dense RGB-D odometry that makes them."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stages.ingest import IngestConfig, SequenceRef, ingest_sequence
from stages.refine import BundleConfig, bundle_adjust
from stages.refine.config import OdometryConfig
from stages.refine.odometry import closure_noise, dense_odometry, odometry_pairs, weighted
from stages.refine.pose_factors import PoseFactors, adjoint, left_errors
from stages.synth import family_config, write_sequence

from .test_bundle import make_scene, perturb, pose_errors


def _random_pose(rng: np.random.Generator, deg: float, m: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.radians(deg) * rng.normal(size=3) / np.sqrt(3)).as_matrix()
    T[:3, 3] = m * rng.normal(size=3)
    return T


def _left(T: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """The bundle's left increment: [exp(omega), v] T."""
    out = T.copy()
    R = Rotation.from_rotvec(delta[:3]).as_matrix()
    out[:3, :3] = R @ T[:3, :3]
    out[:3, 3] = R @ T[:3, 3] + delta[3:]
    return out


def _relative_factors(world_from_cam: np.ndarray, sigma_deg: float, sigma_m: float, rng: np.random.Generator,
                      gap: int = 1) -> PoseFactors:
    """Factors between frames gap apart from the true relative poses, with noise of the stated size."""
    cam_from_world = np.linalg.inv(world_from_cam)
    a = np.arange(len(world_from_cam) - gap)
    b = a + gap
    meas = np.stack([_left(cam_from_world[j] @ world_from_cam[i],
                           np.concatenate([np.radians(sigma_deg) * rng.normal(size=3), sigma_m * rng.normal(size=3)]))
                     for i, j in zip(a, b)])
    info = np.diag([1 / np.radians(sigma_deg) ** 2] * 3 + [1 / sigma_m**2] * 3)
    return PoseFactors(a, b, meas, np.tile(info, (len(a), 1, 1)))


def test_left_error_vanishes_for_a_consistent_measurement_and_its_jacobians_are_right() -> None:
    rng = np.random.default_rng(0)
    for _ in range(5):
        Ca, Cb = _random_pose(rng, 30, 1.0), _random_pose(rng, 30, 1.0)
        M = Cb @ np.linalg.inv(Ca)
        np.testing.assert_allclose(left_errors(Ca[None], Cb[None], M[None]), 0.0, atol=1e-12)
        M = _left(M, np.array([0.002, -0.001, 0.003, 0.004, 0.0, -0.002]))  # a measurement slightly off
        r0 = left_errors(Ca[None], Cb[None], M[None])[0]
        eps = 1e-7
        Ja, Jb = np.zeros((6, 6)), np.zeros((6, 6))
        for k in range(6):
            d = np.zeros(6)
            d[k] = eps
            Ja[:, k] = (left_errors(_left(Ca, d)[None], Cb[None], M[None])[0] - r0) / eps
            Jb[:, k] = (left_errors(Ca[None], _left(Cb, d)[None], M[None])[0] - r0) / eps
        # first order in the error (a few mrad / mm here): the module's constant Jacobians
        np.testing.assert_allclose(Jb, np.eye(6), atol=0.02)
        np.testing.assert_allclose(Ja, -adjoint(M[None])[0], atol=0.05)


def test_accurate_relative_poses_sharpen_a_weakly_constrained_bundle() -> None:
    scene = make_scene(n=20, num_points=400, seed=4, pixel_noise=1.5, depth_noise=(0.01, 0.01))
    initial = perturb(scene.world_from_cam, seed=2, deg=(0.5, 1.0), cm=(1.0, 2.0))
    config = BundleConfig(max_iterations=20)
    plain = bundle_adjust(initial, scene.intrinsics, scene.tracks, scene.pixels, scene.depths, config=config)
    factors = _relative_factors(scene.world_from_cam, 0.02, 0.0005, np.random.default_rng(1))
    joined = bundle_adjust(initial, scene.intrinsics, scene.tracks, scene.pixels, scene.depths, config=config,
                           pose_factors=factors)
    rot0, pos0 = pose_errors(plain.world_from_cam, scene.world_from_cam)
    rot1, pos1 = pose_errors(joined.world_from_cam, scene.world_from_cam)
    assert pos1.mean() < 0.5 * pos0.mean() and rot1.mean() < 0.5 * rot0.mean(), (pos0.mean(), pos1.mean())
    assert joined.final_cost < joined.initial_cost


def test_a_wrong_relative_pose_is_tolerated_by_the_robust_loss() -> None:
    scene = make_scene(n=20, num_points=400, seed=4, pixel_noise=1.5, depth_noise=(0.01, 0.01))
    initial = perturb(scene.world_from_cam, seed=2, deg=(0.5, 1.0), cm=(1.0, 2.0))
    factors = _relative_factors(scene.world_from_cam, 0.02, 0.0005, np.random.default_rng(1))
    factors.cam_b_from_cam_a[7] = _left(factors.cam_b_from_cam_a[7], np.array([0.0, 0.05, 0.0, 0.10, 0.0, 0.0]))
    errors = {}
    for loss in ("linear", "cauchy"):
        result = bundle_adjust(initial, scene.intrinsics, scene.tracks, scene.pixels, scene.depths,
                               config=BundleConfig(max_iterations=20, loss=loss), pose_factors=factors)
        errors[loss] = pose_errors(result.world_from_cam, scene.world_from_cam)[1]
    # one factor 10 cm / 3 deg off: least squares spreads it over the chain, the robust loss all but ignores it
    assert errors["linear"].mean() > 0.015
    assert errors["cauchy"].max() < 0.01 and errors["cauchy"].mean() < 0.25 * errors["linear"].mean(), errors


def test_factors_need_the_lm_solver_and_consistent_shapes() -> None:
    scene = make_scene(n=6, num_points=200)
    factors = _relative_factors(scene.world_from_cam, 0.1, 0.001, np.random.default_rng(0))
    with pytest.raises(ValueError, match="lm"):
        bundle_adjust(scene.world_from_cam, scene.intrinsics, scene.tracks, scene.pixels, scene.depths,
                      config=BundleConfig(solver="scipy"), pose_factors=factors)
    with pytest.raises(ValueError, match="second frames"):
        PoseFactors(np.zeros(3), np.zeros(2), np.zeros((3, 4, 4)), np.zeros((3, 6, 6)))
    with pytest.raises(ValueError, match="outside"):
        bundle_adjust(scene.world_from_cam, scene.intrinsics, scene.tracks, scene.pixels, scene.depths,
                      pose_factors=PoseFactors([0], [6], np.eye(4)[None], np.eye(6)[None]))


def _chain(world_from_cam: np.ndarray, sigma_m: float, rng: np.random.Generator, gaps=(1, 2)) -> PoseFactors:
    """Factors at each gap, their information being an edge's shape only (as Open3D's divided by its N)."""
    parts = [_relative_factors(world_from_cam, 0.005, sigma_m, rng, gap=g) for g in gaps]
    info = np.concatenate([p.information for p in parts]) * sigma_m**2 * 1e-3  # any scale: weighted() sets it
    return PoseFactors(np.concatenate([p.a for p in parts]), np.concatenate([p.b for p in parts]),
                       np.concatenate([p.cam_b_from_cam_a for p in parts]), info)


def test_the_odometry_weight_follows_the_noise_its_triangles_leave_over() -> None:
    world_from_cam = make_scene(n=40, num_points=50, seed=1).world_from_cam
    config = OdometryConfig()
    noise = {}
    for sigma in (0.0005, 0.002):
        factors = _chain(world_from_cam, sigma, np.random.default_rng(7))
        closure, triangles = closure_noise(factors)
        assert triangles == 38  # (x, x + 1, x + 2) for x = 0..37
        out = weighted(factors, config)
        # three edges of sigma per axis leave a closure of about 2.7 sigma (median): noise ~ 0.76 sigma
        assert 0.5 * sigma < out.noise_m < 1.1 * sigma, (sigma, out.noise_m)
        per_axis = np.sqrt(1.0 / np.diagonal(out.information[:, 3:, 3:], axis1=1, axis2=2))
        np.testing.assert_allclose(np.median(per_axis), out.noise_m, rtol=1e-6)
        noise[sigma] = out.noise_m
    assert 3.0 < noise[0.002] / noise[0.0005] < 5.0
    exact = weighted(_chain(world_from_cam, 1e-9, np.random.default_rng(7)), config)
    assert exact.noise_m == config.min_noise_m  # clamped: a perfect closure does not make an edge infinitely sure
    # without triangles (one gap) the fixed weights: points_per_edge points of noise sigma_m
    single = _chain(world_from_cam, 0.001, np.random.default_rng(7), gaps=(1,))
    assert closure_noise(single) == (None, 0)
    fixed = weighted(single, config)
    assert fixed.noise_m is None
    np.testing.assert_allclose(fixed.information, single.information * config.points_per_edge / config.sigma_m**2)


def test_odometry_pairs_follow_the_registered_frames() -> None:
    registered = np.array([True, True, False, True, True, True])
    np.testing.assert_array_equal(odometry_pairs(registered, (1, 2)),
                                  [[0, 1], [0, 3], [1, 3], [1, 4], [3, 4], [3, 5], [4, 5]])
    assert odometry_pairs(np.array([True, False]), (1,)).shape == (0, 2)


@pytest.mark.parametrize("method", ["hybrid", "point_to_plane"])
def test_dense_odometry_refines_perturbed_relative_poses_on_a_rendered_sequence(tmp_path, method: str) -> None:
    folder = write_sequence(tmp_path / "easy", family_config("easy", num_frames=6, width=320, height=240, fps=10.0),
                            seed=5)
    frames = ingest_sequence(SequenceRef(folder.name, folder, "train"), "folder", IngestConfig()).frames.to_pylist()
    gt = np.stack([np.array(r["gt_world_from_cam"]).reshape(4, 4) for r in frames])
    start = perturb(gt, seed=3, deg=(0.5, 1.0), cm=(0.5, 1.0))
    registered = np.ones(len(frames), dtype=bool)
    factors = dense_odometry(frames, start, registered, OdometryConfig(gaps=(1,), method=method))
    assert len(factors) >= 4  # of 5 pairs
    truth = np.linalg.inv(gt[factors.b]) @ gt[factors.a]
    before = np.linalg.inv(start[factors.b]) @ start[factors.a]
    eye = np.eye(4)[None].repeat(len(truth), 0)
    err = left_errors(eye, truth, factors.cam_b_from_cam_a)  # truth M^-1
    err0 = left_errors(eye, truth, before)
    # 2 cm steps at 320 x 240: a few millimetres per pair (at 160 x 120 about a centimetre: too coarse)
    moved, moved0 = np.linalg.norm(err[:, 3:], axis=1), np.linalg.norm(err0[:, 3:], axis=1)
    share = 0.5 if method == "hybrid" else 0.6  # point-to-plane here: 4.7 of 8.4 mm
    assert moved.max() < 0.008 and moved.mean() < share * moved0.mean(), (moved, moved0)
    assert np.all(np.linalg.eigvalsh(factors.information) > 0)
    # an unreadable frame gets no factors and names nothing fatal
    frames[2] = dict(frames[2], depth_path=str(tmp_path / "missing.png"))
    fewer = dense_odometry(frames, start, registered, OdometryConfig(gaps=(1,), method=method))
    assert not np.isin(2, np.concatenate([fewer.a, fewer.b]))


def _chain_factors(n: int, closure_m: float, seed: int) -> PoseFactors:
    """Gap-1 and gap-2 factors along a still camera whose translations carry noise of about ``closure_m``."""
    rng = np.random.default_rng(seed)
    pairs = odometry_pairs(np.ones(n, dtype=bool), (1, 2))
    M = np.eye(4)[None].repeat(len(pairs), 0)
    M[:, :3, 3] = rng.normal(0.0, closure_m / np.sqrt(3.0), (len(pairs), 3))
    return PoseFactors(pairs[:, 0], pairs[:, 1], M, np.eye(6)[None].repeat(len(pairs), 0))


@pytest.mark.parametrize("hybrid_m, plane_m, want", [(0.002, 0.0005, "point_to_plane"), (0.0005, 0.002, "hybrid")])
def test_lower_closure_keeps_the_term_whose_triangles_close_better(monkeypatch, hybrid_m: float, plane_m: float,
                                                                    want: str) -> None:
    from stages.refine import odometry

    made = {"hybrid": _chain_factors(30, hybrid_m, 1), "point_to_plane": _chain_factors(30, plane_m, 2)}
    calls = []

    def fake(frames, world_from_cam, registered, config, pairs, terms):  # noqa: ANN001, ANN202
        calls.extend(terms)
        return {term: made[term] for term in terms}

    monkeypatch.setattr(odometry, "_odometry_terms", fake)
    chosen = dense_odometry([], np.eye(4)[None].repeat(30, 0), np.ones(30, dtype=bool),
                            OdometryConfig(method="lower_closure"))
    assert sorted(calls) == ["hybrid", "point_to_plane"] and chosen is made[want]
    # too few triangles on one side: the other term, whatever its closure
    made["point_to_plane"] = _chain_factors(5, 1e-6, 3)
    assert dense_odometry([], np.eye(4)[None].repeat(30, 0), np.ones(30, dtype=bool),
                          OdometryConfig(method="lower_closure")) is made["hybrid"]
    # both: the two sets side by side, each keeping its own weight
    made["point_to_plane"] = PoseFactors.empty()
    both = dense_odometry([], np.eye(4)[None].repeat(30, 0), np.ones(30, dtype=bool), OdometryConfig(method="both"))
    assert len(both) == len(made["hybrid"]) and both.a.dtype == np.int64
    np.testing.assert_array_equal(both.information, made["hybrid"].information)
    with pytest.raises(ValueError, match="odometry method"):
        OdometryConfig(method="icp")
