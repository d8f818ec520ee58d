"""bundle_adjust and the holdout check on a synthetic room: random 3D points on the walls, a smooth camera
path inside, pixels by projection (+ noise), depth = true z (optionally biased) + noise growing with z^2.
No rendering: tracks come straight from which points each frame sees."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stages.evaluate.alignment import umeyama_alignment
from stages.refine import BundleConfig, Tracks, build_tracks, bundle_adjust, holdout_error, split_holdout

WIDTH, HEIGHT = 640, 480
INTRINSICS = np.array([525.0, 525.0, 319.5, 239.5])  # pixel (0, 0) = centre of the top-left pixel
ROOM_HALF_SIZE = np.array([3.0, 1.5, 3.0])  # m; y points down as in OpenCV camera axes


@dataclass
class Scene:
    world_from_cam: np.ndarray  # [N x 4 x 4] ground truth
    intrinsics: np.ndarray  # [N x 4]
    tracks: Tracks
    uv: np.ndarray  # [O' x 2] every observation, indexed by offsets[frame] + keypoint
    z: np.ndarray  # [O'] measured depth (0 = none)
    offsets: np.ndarray  # [N + 1]

    def pixels(self, frame: np.ndarray, keypoint: np.ndarray) -> np.ndarray:
        return self.uv[self.offsets[frame] + keypoint]

    def depths(self, frame: np.ndarray, keypoint: np.ndarray) -> np.ndarray:
        return self.z[self.offsets[frame] + keypoint]


def room_points(count: int, rng: np.random.Generator) -> np.ndarray:
    """[count x 3] points uniformly on the six faces of the room box."""
    h = ROOM_HALF_SIZE
    areas = np.array([h[1] * h[2], h[1] * h[2], h[0] * h[2], h[0] * h[2], h[0] * h[1], h[0] * h[1]])
    face = rng.choice(6, count, p=areas / areas.sum())
    points = rng.uniform(-1, 1, (count, 3)) * h
    axis = face // 2
    points[np.arange(count), axis] = np.where(face % 2 == 0, -1.0, 1.0) * h[axis]
    return points


def camera_path(n: int, yaw_total_deg: float) -> np.ndarray:
    """[n x 4 x 4] world_from_cam: a smooth pan with some pitch/roll wobble and ~1 m of travel."""
    t = np.linspace(0.0, 1.0, n)
    yaw = np.deg2rad(yaw_total_deg) * t
    pitch, roll = np.deg2rad(5) * np.sin(2 * np.pi * 1.3 * t), np.deg2rad(3) * np.sin(2 * np.pi * 0.7 * t)
    angles = np.stack([yaw, pitch, roll], 1)
    position = np.stack([0.8 * np.sin(np.pi * t), 0.2 * np.sin(2 * np.pi * t), 0.8 - 0.8 * np.cos(np.pi * t)], 1)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.from_euler("YXZ", angles).as_matrix()
    poses[:, :3, 3] = position
    return poses


def make_scene(
    n: int = 30,
    num_points: int = 6000,
    seed: int = 0,
    pixel_noise: float = 0.5,
    depth_bias: float = 0.0,
    depth_noise: tuple[float, float] = (0.002, 0.002),  # sigma = a + b * z^2 (m)
    yaw_per_frame_deg: float = 0.75,
    max_track_length: int = 0,  # > 0: cut tracks into pieces this long (shorter, more realistic tracks)
) -> Scene:
    rng = np.random.default_rng(seed)
    points = room_points(num_points, rng)
    gt = camera_path(n, yaw_per_frame_deg * n)
    uvs, zs, ids = [], [], []
    fx, fy, cx, cy = INTRINSICS
    for f in range(n):
        cam = (points - gt[f, :3, 3]) @ gt[f, :3, :3]  # cam_from_world applied: R^T (X - t)
        z = cam[:, 2]
        safe = np.where(z > 0.3, z, 1.0)
        u, v = fx * cam[:, 0] / safe + cx, fy * cam[:, 1] / safe + cy
        idx = np.flatnonzero((z > 0.3) & (z < 6.0) & (u > -0.5) & (u < WIDTH - 0.5) & (v > -0.5) & (v < HEIGHT - 0.5))
        uvs.append(np.stack([u[idx], v[idx]], 1) + rng.normal(0.0, pixel_noise, (len(idx), 2)))
        sigma = depth_noise[0] + depth_noise[1] * z[idx] ** 2
        zs.append(z[idx] * (1.0 + depth_bias) + sigma * rng.normal(size=len(idx)))
        ids.append(idx)
    tracks, offsets = tracks_from_views(ids, max_track_length)
    return Scene(gt, np.tile(INTRINSICS, (n, 1)), tracks, np.concatenate(uvs), np.concatenate(zs), offsets)


def tracks_from_views(ids: list[np.ndarray], max_track_length: int = 0) -> tuple[Tracks, np.ndarray]:
    """Tracks of the points each frame sees (ids[f]: point ids, in the order of the frame's keypoints) and the
    keypoint offsets [N + 1] of the frames; tracks seen fewer than twice are dropped, and with
    ``max_track_length`` > 0 longer ones are cut into pieces that long."""
    n = len(ids)
    offsets = np.concatenate([[0], np.cumsum([len(i) for i in ids])])
    point_id, frame = np.concatenate(ids), np.repeat(np.arange(n), [len(i) for i in ids])
    keypoint = np.arange(len(point_id)) - offsets[frame]
    sort = np.lexsort((frame, point_id))
    point_id, frame, keypoint = point_id[sort], frame[sort], keypoint[sort]
    if max_track_length:
        rank = np.arange(len(point_id)) - np.searchsorted(point_id, point_id)
        point_id = point_id.astype(np.int64) * n + rank // max_track_length
    _, track = np.unique(point_id, return_inverse=True)
    tracks = Tracks(frame, keypoint, track, int(track.max()) + 1)
    return tracks.select(tracks.lengths() >= 2), offsets


def perturb(world_from_cam: np.ndarray, seed: int, deg=(1.0, 2.0), cm=(3.0, 5.0)) -> np.ndarray:
    """Every frame but 0 rotated by deg and moved by cm (uniform ranges, random directions)."""
    rng = np.random.default_rng(seed)
    out = world_from_cam.copy()
    for i in range(1, len(out)):
        axis = rng.normal(size=3)
        axis *= np.deg2rad(rng.uniform(*deg)) / np.linalg.norm(axis)
        move = rng.normal(size=3)
        move *= rng.uniform(*cm) / 100.0 / np.linalg.norm(move)
        out[i, :3, :3] = Rotation.from_rotvec(axis).as_matrix() @ out[i, :3, :3]
        out[i, :3, 3] += move
    return out


def pose_errors(estimate: np.ndarray, reference: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per frame rotation error (deg) and position error (m), no alignment."""
    rel = np.einsum("nji,njk->nik", estimate[:, :3, :3], reference[:, :3, :3])
    angle = Rotation.from_matrix(rel).magnitude()  # exact near 0, unlike arccos of the trace
    return np.rad2deg(angle), np.linalg.norm(estimate[:, :3, 3] - reference[:, :3, 3], axis=1)


def ate_rmse(estimate: np.ndarray, reference: np.ndarray, with_scale: bool = False) -> tuple[float, float]:
    """(ATE RMSE in m after Umeyama SE(3) / Sim(3) alignment of the positions, the alignment's scale)."""
    align = umeyama_alignment(estimate[:, :3, 3], reference[:, :3, 3], with_scale=with_scale)
    moved = align.apply(estimate[:, :3, 3])
    return float(np.sqrt(np.mean(np.sum((moved - reference[:, :3, 3]) ** 2, axis=1)))), align.scale


def run(scene: Scene, initial: np.ndarray, tracks: Tracks | None = None, **config) -> np.ndarray:
    result = bundle_adjust(
        initial, scene.intrinsics, scene.tracks if tracks is None else tracks, scene.pixels, scene.depths,
        config=BundleConfig(**config),
    )  # fmt: skip
    return result.world_from_cam


# --- (a) no drift from perfect inputs ------------------------------------------------------------------


def test_perfect_inputs_keep_the_poses() -> None:
    scene = make_scene(n=20, pixel_noise=0.0, depth_noise=(0.0, 0.0))
    result = bundle_adjust(scene.world_from_cam, scene.intrinsics, scene.tracks, scene.pixels, scene.depths)
    rot, pos = pose_errors(result.world_from_cam, scene.world_from_cam)
    assert rot.max() < 1e-6 and pos.max() < 1e-8
    assert result.initial_cost < 1e-12 and result.final_cost < 1e-12
    assert result.num_observations == len(scene.tracks) and result.num_tracks == scene.tracks.num_tracks


# --- (b) convergence from perturbed poses ---------------------------------------------------------------


@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_perturbed_poses_converge(loss: str) -> None:
    scene = make_scene(n=30)
    initial = perturb(scene.world_from_cam, seed=1)
    rot0, pos0 = pose_errors(initial, scene.world_from_cam)
    assert rot0[1:].min() > 0.99 and pos0[1:].min() > 0.0299
    result = bundle_adjust(
        initial, scene.intrinsics, scene.tracks, scene.pixels, scene.depths, config=BundleConfig(loss=loss)
    )
    rot, pos = pose_errors(result.world_from_cam, scene.world_from_cam)
    assert rot.max() < 0.3 and pos.max() < 0.01, (rot.max(), pos.max())
    assert result.final_cost < 0.05 * result.initial_cost
    np.testing.assert_array_equal(result.world_from_cam[0], initial[0])  # frame 0 fixes the gauge


def test_observations_without_depth_and_outliers_are_tolerated() -> None:
    scene = make_scene(n=30, seed=2)
    rng = np.random.default_rng(5)
    scene.z[rng.random(len(scene.z)) < 0.3] = 0.0  # 30% holes in the depth map
    wrong = rng.random(len(scene.uv)) < 0.03  # 3% gross pixel outliers
    scene.uv[wrong] += rng.uniform(-60, 60, (int(wrong.sum()), 2))
    rot, pos = pose_errors(run(scene, perturb(scene.world_from_cam, seed=2)), scene.world_from_cam)
    assert rot.max() < 0.3 and pos.max() < 0.01, (rot.max(), pos.max())


# --- (c) scale --------------------------------------------------------------------------------------


def _scaled(world_from_cam: np.ndarray, scale: float) -> np.ndarray:
    out = world_from_cam.copy()
    out[:, :3, 3] = world_from_cam[0, :3, 3] + scale * (world_from_cam[:, :3, 3] - world_from_cam[0, :3, 3])
    return out


def test_initial_trajectory_scale_error_is_reduced() -> None:
    """A 3% trajectory scale error from registration, with depth that is noisy (z^2) but unbiased."""
    scene = make_scene(n=60)
    initial = _scaled(scene.world_from_cam, 1.03)
    before, _ = ate_rmse(initial, scene.world_from_cam)
    refined = run(scene, initial)
    after, _ = ate_rmse(refined, scene.world_from_cam)
    assert before > 0.01
    assert after < 0.2 * before, (before, after)
    # The scale comes from the depth prior (without it, damping alone leaves ~0.7% of the error).
    _, scale = ate_rmse(refined, scene.world_from_cam, with_scale=True)
    assert abs(scale - 1.0) < 0.002, scale


def test_uniform_depth_bias_sets_the_scale() -> None:
    """Limitation, pinned down: a depth map that is uniformly 3% too long is indistinguishable from a
    3% larger scene, so the bundle adjustment takes the depth's scale (and the holdout check agrees)."""
    scene = make_scene(n=40, depth_bias=0.03)
    kept, held = split_holdout(scene.tracks, seed=0)
    refined = run(scene, scene.world_from_cam, tracks=kept)
    _, scale = ate_rmse(refined, scene.world_from_cam, with_scale=True)
    assert abs(1.0 / scale - 1.03) < 0.005, scale
    assert holdout_error(refined, scene.intrinsics, held, scene.pixels, scene.depths) < holdout_error(
        scene.world_from_cam, scene.intrinsics, held, scene.pixels, scene.depths
    )


# --- (d) windows ---------------------------------------------------------------------------------------


def test_windows_match_one_big_window() -> None:
    scene = make_scene(n=120, num_points=3000, max_track_length=15)
    initial = perturb(scene.world_from_cam, seed=4)
    windowed = bundle_adjust(
        initial, scene.intrinsics, scene.tracks, scene.pixels, scene.depths, config=BundleConfig(window=40, overlap=10)
    )
    single = run(scene, initial, window=120)
    assert windowed.num_windows == 4
    rot_w, pos_w = pose_errors(windowed.world_from_cam, scene.world_from_cam)
    rot_s, pos_s = pose_errors(single, scene.world_from_cam)
    assert rot_w.max() < 0.3 and pos_w.max() < 0.02, (rot_w.max(), pos_w.max())
    assert rot_w.mean() < 1.5 * rot_s.mean() + 0.02 and pos_w.mean() < 1.5 * pos_s.mean() + 0.002, (
        rot_w.mean(), rot_s.mean(), pos_w.mean(), pos_s.mean(),
    )  # fmt: skip


def test_fixed_frames_and_unconstrained_frames_keep_their_poses() -> None:
    scene = make_scene(n=24, seed=6)
    initial = perturb(scene.world_from_cam, seed=6)
    initial[[0, 5]] = scene.world_from_cam[[0, 5]]
    lonely = scene.tracks.select(np.ones(scene.tracks.num_tracks, bool))
    drop = lonely.frame == 23  # frame 23 has no observations left
    lonely = Tracks(lonely.frame[~drop], lonely.keypoint[~drop], lonely.track[~drop], lonely.num_tracks)
    result = bundle_adjust(
        initial, scene.intrinsics, lonely, scene.pixels, scene.depths, fixed=np.array([0, 5]),
        config=BundleConfig(window=12, overlap=4),
    )  # fmt: skip
    np.testing.assert_array_equal(result.world_from_cam[[0, 5, 23]], initial[[0, 5, 23]])
    rot, pos = pose_errors(result.world_from_cam[:23], scene.world_from_cam[:23])
    assert rot.max() < 0.3 and pos.max() < 0.01
    mask = np.zeros(24, bool)
    mask[[0, 5]] = True
    same = bundle_adjust(initial, scene.intrinsics, lonely, scene.pixels, scene.depths, fixed=mask,
                         config=BundleConfig(window=12, overlap=4))  # fmt: skip
    np.testing.assert_allclose(same.world_from_cam, result.world_from_cam)


def test_scipy_solver_reaches_the_same_optimum() -> None:
    """Cross-check of the LM/Schur solver against scipy's trf on the same residuals (linear loss)."""
    scene = make_scene(n=8, num_points=3000, seed=7)
    initial = perturb(scene.world_from_cam, seed=7, deg=(0.3, 0.5), cm=(1.0, 2.0))
    lm = run(scene, initial, loss="linear")
    sp = run(scene, initial, loss="linear", solver="scipy", max_iterations=50)
    rot, pos = pose_errors(lm, sp)
    assert rot.max() < 2e-3 and pos.max() < 2e-5, (rot.max(), pos.max())


def test_point_passes_speed_up_a_robust_loss_near_its_bend() -> None:
    """With keypoints trusted to about their noise (Cauchy bending at 1 sigma, the refine stage's setting) most
    residuals sit at the loss's bend, where the IRLS model overrates the curvature and LM creeps (the actual
    decrease runs at 1.5-2x the predicted one). Re-solving the points with the poses held after each step gets
    in 4 iterations most of what plain LM gets in 30, and never raises the cost."""
    scene = make_scene(n=24, num_points=4000, pixel_noise=0.4, seed=3)
    initial = _scaled(perturb(scene.world_from_cam, seed=4, deg=(0.2, 0.5), cm=(0.5, 1.0)), 0.97)

    def final_cost(iterations: int, passes: int) -> float:
        return bundle_adjust(initial, scene.intrinsics, scene.tracks, scene.pixels, scene.depths,
                             config=BundleConfig(loss="cauchy", loss_scale=1.0, pixel_sigma=0.3, window=200,
                                                 max_iterations=iterations, point_passes=passes)).final_cost

    plain, passes, converged = final_cost(4, 0), final_cost(4, 2), final_cost(30, 0)
    assert passes < plain, (passes, plain)
    assert passes - converged < 0.5 * (plain - converged), (plain, passes, converged)


def test_tracks_from_pairwise_matches_feed_the_bundle_adjustment() -> None:
    """The intended use: pairwise matches of window pairs -> build_tracks -> bundle_adjust."""
    scene = make_scene(n=20, num_points=4000, seed=8)
    point = np.zeros(len(scene.uv), np.int64) - 1
    point[scene.offsets[scene.tracks.frame] + scene.tracks.keypoint] = scene.tracks.track
    pairs, matches = [], []
    for i in range(20):
        for j in range(i + 1, min(i + 4, 20)):
            ki, kj = point[scene.offsets[i] : scene.offsets[i + 1]], point[scene.offsets[j] : scene.offsets[j + 1]]
            common, a, b = np.intersect1d(ki, kj, return_indices=True)
            ok = common >= 0
            pairs.append((i, j))
            matches.append(np.stack([a[ok], b[ok]], 1))
    tracks = build_tracks(np.array(pairs), matches)
    rot, pos = pose_errors(run(scene, perturb(scene.world_from_cam, seed=8), tracks=tracks), scene.world_from_cam)
    assert rot.max() < 0.3 and pos.max() < 0.01


def test_bad_inputs_raise_clear_errors() -> None:
    scene = make_scene(n=5, num_points=1000)
    with pytest.raises(ValueError, match="intrinsics"):
        bundle_adjust(scene.world_from_cam, scene.intrinsics[:4], scene.tracks, scene.pixels, scene.depths)
    with pytest.raises(ValueError, match="pixels must return"):
        bundle_adjust(scene.world_from_cam, scene.intrinsics, scene.tracks, lambda f, k: np.zeros((3, 2)), scene.depths)
    with pytest.raises(ValueError, match="outside"):
        bundle_adjust(scene.world_from_cam[:3], scene.intrinsics[:3], scene.tracks, scene.pixels, scene.depths)
    with pytest.raises(ValueError, match="overlap"):
        BundleConfig(window=10, overlap=10)
    with pytest.raises(ValueError, match="loss"):
        BundleConfig(loss="tukey")


# --- (e) holdout -----------------------------------------------------------------------------------


def test_split_holdout_holds_whole_tracks_aside() -> None:
    scene = make_scene(n=10, num_points=2000)
    kept, held = split_holdout(scene.tracks, fraction=0.2, seed=3)
    assert kept.num_tracks + held.num_tracks == scene.tracks.num_tracks
    assert held.num_tracks == round(0.2 * scene.tracks.num_tracks)
    assert len(kept) + len(held) == len(scene.tracks)
    nodes = lambda t: set(zip(t.frame.tolist(), t.keypoint.tolist()))  # noqa: E731
    assert not nodes(kept) & nodes(held)
    again, _ = split_holdout(scene.tracks, fraction=0.2, seed=3)
    np.testing.assert_array_equal(again.keypoint, kept.keypoint)


def test_holdout_error_follows_pose_quality() -> None:
    scene = make_scene(n=30, seed=9)
    kept, held = split_holdout(scene.tracks, fraction=0.15, seed=0)
    score = lambda poses: holdout_error(poses, scene.intrinsics, held, scene.pixels, scene.depths)  # noqa: E731
    perturbed = perturb(scene.world_from_cam, seed=9)
    refined = run(scene, perturbed, tracks=kept)
    truth, bad, better = score(scene.world_from_cam), score(perturbed), score(refined)
    assert truth < 2.0 and bad > 5 * truth
    assert better < 0.5 * bad and better < 1.2 * truth, (truth, bad, better)
    slightly = perturb(scene.world_from_cam, seed=10, deg=(0.2, 0.3), cm=(0.5, 1.0))
    assert truth < score(slightly) < bad
    nothing = held.select(np.zeros(held.num_tracks, bool))
    assert np.isnan(holdout_error(scene.world_from_cam, scene.intrinsics, nothing, scene.pixels, scene.depths))
