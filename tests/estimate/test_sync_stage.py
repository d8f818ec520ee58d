"""The sync stage's graph handling: isolated frames interpolated, components solved apart and placed across
their bridges, loops proposed from poses."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import syncmatch
from stages.sync import Graph, SyncStageConfig, fill_unregistered, pose_loop_candidates, solve
from syncmatch import relative_transforms
from syncmatch.geometry import axis_angle_to_matrix, random_walk_poses


def _graph(poses: np.ndarray, pairs: list[tuple[int, int]]) -> Graph:
    p = np.array(pairs, dtype=np.int64)
    rel = relative_transforms(torch.from_numpy(poses), torch.from_numpy(p)).numpy()
    return Graph(p, rel, np.ones(len(p)))


def _aligned_error(est: np.ndarray, ref: np.ndarray, frames: list[int]) -> float:
    anchor = frames[0]
    est = np.linalg.inv(est[anchor]) @ est[frames]
    ref = np.linalg.inv(ref[anchor]) @ ref[frames]
    return float(np.abs(est - ref).max())


def test_an_unregistered_frame_is_interpolated_between_its_neighbours() -> None:
    truth = random_walk_poses(10, torch.Generator().manual_seed(0)).numpy()
    pairs = [(i, i + 1) for i in range(9) if 5 not in (i, i + 1)] + [(4, 6)]
    solution = solve(10, _graph(truth, pairs), SyncStageConfig())
    assert not solution.registered[5] and solution.registered.sum() == 9
    poses, kinds = fill_unregistered(solution, np.arange(10, dtype=float))
    assert kinds[5] == "interpolated" and kinds.count("registered") == 9
    assert np.isfinite(poses).all()
    ref = np.linalg.inv(poses[0])
    mid = ref @ poses[5]
    expected = 0.5 * ((ref @ poses[4])[:3, 3] + (ref @ poses[6])[:3, 3])
    np.testing.assert_allclose(mid[:3, 3], expected, atol=1e-9)
    assert _aligned_error(poses, truth, [0, 1, 2, 3, 4, 6, 7, 8, 9]) < 1e-6


def test_two_components_are_bridged_and_each_keeps_its_shape() -> None:
    truth = random_walk_poses(12, torch.Generator().manual_seed(1)).numpy()
    pairs = [(i, i + 1) for i in range(5)] + [(i, i + 1) for i in range(6, 11)]
    solution = solve(12, _graph(truth, pairs), SyncStageConfig())
    assert solution.components == 2 and solution.registered.all()
    assert solution.bridged[6:].all() != solution.bridged[:6].all()
    assert _aligned_error(solution.world_from_cam, truth, list(range(6))) < 1e-6
    assert _aligned_error(solution.world_from_cam, truth, list(range(6, 12))) < 1e-6


def test_nothing_registered_gives_identity_poses_all_interpolated() -> None:
    solution = solve(4, Graph(np.zeros((0, 2), np.int64), np.zeros((0, 4, 4)), np.zeros(0)), SyncStageConfig())
    poses, kinds = fill_unregistered(solution, np.arange(4, dtype=float))
    assert kinds == ["interpolated"] * 4 and np.allclose(poses, np.eye(4))


def test_pose_loops_pair_revisits_far_apart_in_time() -> None:
    n = 100
    angle = np.linspace(0, 4 * np.pi, n, endpoint=False)  # two laps of a circle
    poses = np.repeat(np.eye(4)[None], n, axis=0)
    poses[:, 0, 3], poses[:, 1, 3] = 2 * np.cos(angle), 2 * np.sin(angle)
    conf = SyncStageConfig(loop_min_gap=30, loop_per_frame=1, loop_max_distance_m=0.2)
    loops = pose_loop_candidates(poses, np.ones(n, bool), set(), conf)
    assert len(loops) > 0 and set((loops[:, 1] - loops[:, 0]).tolist()) == {50}
    assert len(pose_loop_candidates(poses, np.ones(n, bool), {tuple(p) for p in loops.tolist()}, conf)) == 0


@pytest.mark.parametrize("depth_verified", [False, True])
def test_consistent_wrong_long_pairs_do_not_outvote_the_short_ones(depth_verified: bool) -> None:
    """Repeated structure (identical walls) registers far-apart frames consistently but 90 degrees off; a
    room's corners can make such pairs agree in depth too (sparse_easy), and a verified pair is exempt only
    from the gate that drift can exceed, not from the one a quarter turn does."""
    n = 30
    truth = random_walk_poses(n, torch.Generator().manual_seed(2), step_deg=2.0, step_m=0.03).numpy()
    turn = np.eye(4)
    turn[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    ghost = truth.copy()
    ghost[15:] = turn @ truth[15:]  # where the second half "seems" to be, seen from the first half
    short = [(i, j) for i in range(n) for j in range(i + 1, min(n, i + 4))]
    cross = [(i, j) for i in range(15) for j in range(15, n) if j - i > 4]
    rel_short = relative_transforms(torch.from_numpy(truth), torch.tensor(short)).numpy()
    rel_cross = relative_transforms(torch.from_numpy(ghost), torch.tensor(cross)).numpy()
    verified = np.array([False] * len(short) + [depth_verified] * len(cross))
    graph = Graph(np.array(short + cross), np.concatenate([rel_short, rel_cross]), np.ones(len(short) + len(cross)),
                  verified)
    assert len(cross) > len(short)  # the wrong pairs are the majority
    solution = solve(n, graph, SyncStageConfig())
    assert _aligned_error(solution.world_from_cam, truth, list(range(n))) < 1e-5
    assert solution.dropped[len(short):].all() and not solution.dropped[:len(short)].any()


def test_verified_long_pairs_skip_the_gate_that_a_drifting_chain_would_fail() -> None:
    """Short pairs with a shared bias (their cycles close) drift 12 deg over 240 frames; the exact loop
    closures disagree with that by more than the gate's 10 deg and are dropped, unless the depth maps verified
    them: then they are used and the drift goes."""
    n = 240
    truth = random_walk_poses(n, torch.Generator().manual_seed(4), step_deg=1.0, step_m=0.02).numpy()
    short = [(i, j) for i in range(n) for j in range(i + 1, min(n, i + 3))]
    loops = [(i, i + 200) for i in range(0, 40, 4)]
    pairs = np.array(short + loops)
    rel = relative_transforms(torch.from_numpy(truth), torch.from_numpy(pairs)).numpy()
    bias = axis_angle_to_matrix(torch.tensor([0.0, 0.0, np.radians(0.05)], dtype=torch.float64)).numpy()
    for k, (i, j) in enumerate(short):
        rel[k, :3, :3] = rel[k, :3, :3] @ np.linalg.matrix_power(bias, j - i)
    verified = np.zeros(len(pairs), bool)
    verified[len(short):] = True
    plain = solve(n, Graph(pairs, rel, np.ones(len(pairs))), SyncStageConfig())
    trusted = solve(n, Graph(pairs, rel, np.ones(len(pairs)), verified), SyncStageConfig())
    assert plain.dropped[len(short):].all() and not trusted.dropped[len(short):].any()
    assert _aligned_error(trusted.world_from_cam, truth, list(range(n))) < 0.5 * _aligned_error(
        plain.world_from_cam, truth, list(range(n)))


def test_two_components_with_a_long_pair_inside_one_are_bridged_not_an_error() -> None:
    # Seen on a real run: the short-pair check solved the short pairs of a graph that has several
    # components anyway, and that solve refused the disconnected graph.
    truth = random_walk_poses(12, torch.Generator().manual_seed(2)).numpy()
    pairs = [(0, 1)] + [(i, i + 1) for i in range(2, 11)] + [(2, 11)]
    solution = solve(12, _graph(truth, pairs), SyncStageConfig())
    assert solution.components == 2 and solution.registered.all()
    assert _aligned_error(solution.world_from_cam, truth, list(range(2, 12))) < 1e-6


def _gap_graph(n: int = 60, gap: tuple[int, int] = (28, 31), rot_deg: float = 1.5, trans_m: float = 0.02,
               seed: int = 0) -> tuple[np.ndarray, Graph]:
    """A video of n frames with window-3 pairs, noisy like real registrations, and no pair at all over
    the frames of ``gap`` (inclusive): two components with an unmatched gap between them."""
    truth = random_walk_poses(n, torch.Generator().manual_seed(3), step_deg=2.0, step_m=0.03).numpy()
    lo, hi = gap
    pairs = np.array([(i, j) for i in range(n) for j in range(i + 1, min(n, i + 4)) if j < lo or i > hi])
    rel = relative_transforms(torch.from_numpy(truth), torch.from_numpy(pairs)).numpy()
    rng = np.random.default_rng(seed)
    for k in range(len(rel)):
        noise = np.eye(4)
        noise[:3, :3] = axis_angle_to_matrix(torch.from_numpy(rng.normal(0, np.radians(rot_deg), 3))).numpy()
        noise[:3, 3] = rng.normal(0, trans_m, 3)
        rel[k] = rel[k] @ noise
    return truth, Graph(pairs, rel, rng.uniform(0.2, 1.0, len(pairs)))


def _steps(poses: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)


@pytest.mark.parametrize("noise", [(1.5, 0.02), (4.0, 0.06)])
def test_a_bridged_component_stays_next_to_its_neighbour(noise: tuple[float, float]) -> None:
    """Issue 16: a weak bridge edge once carried a component ~100 m away. Each component is now solved on
    its own and placed rigidly across the gap: no step of the exported trajectory exceeds the largest
    registered step of the sequence by much, and the whole trajectory stays in the scene."""
    n, (lo, hi) = 60, (28, 31)
    truth, graph = _gap_graph(n, (lo, hi), *noise)
    solution = solve(n, graph, SyncStageConfig())
    assert solution.components == 2 and solution.bridged[hi + 1:].all() != solution.bridged[:lo].all()
    poses, kinds = fill_unregistered(solution, np.arange(n, dtype=float))
    assert kinds[lo:hi + 1] == ["interpolated"] * (hi + 1 - lo)
    steps = _steps(poses)
    registered_steps = np.concatenate([steps[:lo - 1], steps[hi + 1:]])  # between registered neighbours
    assert steps.max() <= 1.25 * registered_steps.max()
    extent = float(np.ptp(truth[:, :3, 3], axis=0).max())
    centre = poses[:lo, :3, 3].mean(axis=0)
    assert np.linalg.norm(poses[:, :3, 3] - centre, axis=1).max() < 2 * extent  # nothing thrown out of the scene
    # Each component keeps its own solution's shape (placing it is one rigid motion).
    alone_pairs = graph.pairs[graph.pairs[:, 0] > hi] - (hi + 1)
    keep = graph.pairs[:, 0] > hi
    alone = solve(n - hi - 1, Graph(alone_pairs, graph.transforms[keep], graph.confidence[keep]), SyncStageConfig())
    assert _aligned_error(poses, np.concatenate([np.full((hi + 1, 4, 4), np.nan), alone.world_from_cam]),
                          list(range(hi + 1, n))) < 1e-6


def test_the_joint_solve_with_a_weak_bridge_edge_carries_a_component_away() -> None:
    """Why the components are no longer solved jointly: on the same noisy graph, one solve with a weak
    identity bridge lets the far component's net imbalance travel through the bridge (metres)."""
    n, (lo, hi) = 60, (28, 31)
    _, graph = _gap_graph(n, (lo, hi), 4.0, 0.06)
    nodes = np.unique(graph.pairs)
    local = np.full(n, -1)
    local[nodes] = np.arange(len(nodes))
    p, t, c, bridges = syncmatch.bridge_components(len(nodes), torch.from_numpy(local[graph.pairs]),
                                                   torch.from_numpy(graph.transforms), torch.from_numpy(graph.confidence))
    joint = syncmatch.robust_synchronize(len(nodes), p, t, c).world_from_cam.numpy()
    jump = float(np.linalg.norm(joint[lo, :3, 3] - joint[lo - 1, :3, 3]))  # across the bridge (local indices)
    placed = solve(n, graph, SyncStageConfig()).world_from_cam
    assert bridges == [(lo - 1, lo)]
    assert jump > 1.0 and float(np.linalg.norm(placed[hi + 1, :3, 3] - placed[lo - 1, :3, 3])) < 0.5


def test_bridge_steps_across_a_gap_of_unregistered_frames() -> None:
    n, (lo, hi) = 40, (22, 24)  # the earlier component is the larger one: the later one is placed after it
    _, graph = _gap_graph(n, (lo, hi), seed=2)
    solution = solve(n, graph, SyncStageConfig(bridge_step="identity"))
    np.testing.assert_allclose(solution.world_from_cam[hi + 1], solution.world_from_cam[lo - 1], atol=1e-9)
    # constant velocity: the last registered step, once per frame of the gap (4 here: 21 -> 25), not
    # once per registered view
    poses = solve(n, graph, SyncStageConfig()).world_from_cam
    step = np.linalg.inv(poses[lo - 2]) @ poses[lo - 1]
    np.testing.assert_allclose(np.linalg.inv(poses[lo - 1]) @ poses[hi + 1], np.linalg.matrix_power(step, hi + 2 - lo),
                               atol=1e-9)
    with pytest.raises(ValueError, match="bridge_step"):
        SyncStageConfig(bridge_step="teleport")


def test_frames_whose_only_pairs_have_zero_confidence_are_left_to_interpolation() -> None:
    truth = random_walk_poses(8, torch.Generator().manual_seed(4)).numpy()
    graph = _graph(truth, [(i, i + 1) for i in range(7)])
    graph.confidence[6] = 0.0  # frame 7's only pair
    solution = solve(8, graph, SyncStageConfig())
    assert solution.registered[:7].all() and not solution.registered[7] and solution.components == 1
    assert _aligned_error(solution.world_from_cam, truth, list(range(7))) < 1e-6


def test_a_stretch_turned_against_its_neighbouring_frames_shows_as_two_breaks() -> None:
    """sparse_easy before the verified pairs' rotation bound: frames 32-101 turned by 90 deg (62 cm ATE) while
    the median residual, the depth agreement and every other quality check passed."""
    from stages.sync.sync import short_pair_breaks

    n = 40
    truth = random_walk_poses(n, torch.Generator().manual_seed(5), step_deg=2.0, step_m=0.03).numpy()
    turn = np.eye(4)
    turn[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    wrong = truth.copy()
    wrong[12:30] = turn @ truth[12:30]
    pairs = np.array([(i, j) for i in range(n) for j in range(i + 1, min(n, i + 4))] + [(0, 35), (5, 20)])

    def breaks(poses: np.ndarray, edges: np.ndarray) -> list[int]:
        edges_t = torch.from_numpy(edges)
        measured = relative_transforms(torch.from_numpy(truth), edges_t)
        rot, trans = (v.numpy() for v in syncmatch.pair_residuals(torch.from_numpy(poses), edges_t, measured))
        return short_pair_breaks(n, edges, rot, trans, 4, 10.0, 0.3).tolist()

    assert breaks(truth, pairs) == [] and breaks(wrong, pairs) == [11, 29]
    # a boundary no short pair crosses (a covered lens) is not a break: the components check covers it
    assert breaks(truth, pairs[(pairs[:, 0] >= 20) | (pairs[:, 1] <= 17)]) == []
