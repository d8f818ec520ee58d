"""Graph synchronization, components, bridging and robust synchronization.

Timing (benchmarks/graph_sync_benchmark.py on this 2-core CPU shared with other jobs, load 3-4,
best of 3-5 runs, ranges over four runs): N = 2000 frames, window 5 + 200 random long edges
(8,190 edges): synchronize_graph 47-150 ms (57 ms per call when profiled alone), the same two
systems by block-Jacobi CG 185-315 ms, synchronize_sparse on the window edges alone 0.8-2.3 s,
robust_synchronize 0.56-0.73 s. N = 4000: synchronize_graph 100-240 ms, CG 1.7-8.3 s,
robust_synchronize 0.63-1.6 s.
"""

import math

import numpy as np
import pytest
import torch

from syncmatch.geometry import (
    axis_angle_to_matrix,
    invert_transform,
    make_transform,
    pose_errors,
    project_to_so3,
    random_walk_poses,
    relative_transforms,
)
from syncmatch.graph_sync import (
    RobustSyncConfig,
    RobustSyncResult,
    bridge_components,
    component_bridges,
    connected_components,
    pair_residuals,
    place_components,
    robust_synchronize,
    synchronize_graph,
)
from syncmatch.sparse_sync import synchronize_sparse
from syncmatch.synchronization import SynchronizationError, canonical_edges, solve_translations_dense

from .helpers import noisy_relative, random_poses, trajectory, window_pairs


def _long_edges(n, count, min_span, g):
    a = torch.randint(0, n, (8 * count,), generator=g)
    b = torch.randint(0, n, (8 * count,), generator=g)
    far = (a - b).abs() >= min_span
    return torch.stack([a[far], b[far]], 1)[:count]  # either orientation


def _dense_reference(n, pairs, rel, conf):
    """The anchored normal equations written out densely, edge by edge."""
    p, t, c = canonical_edges(n, pairs, rel, conf)
    mat = np.zeros((3 * n, 3 * n))
    for (a, b), T, w in zip(p.tolist(), t.numpy(), c.numpy()):
        R = T[:3, :3]
        for v in (a, b):
            mat[3 * v:3 * v + 3, 3 * v:3 * v + 3] += w * np.eye(3)
        mat[3 * a:3 * a + 3, 3 * b:3 * b + 3] -= w * R
        mat[3 * b:3 * b + 3, 3 * a:3 * a + 3] -= w * R.T
    # Y_0 = I is known: move its column to the right-hand side.
    y = np.linalg.solve(mat[3:, 3:], -mat[3:, :3])
    rot = torch.cat([torch.eye(3, dtype=torch.float64)[None],
                     project_to_so3(torch.from_numpy(y.reshape(n - 1, 3, 3)).transpose(-1, -2))])
    return make_transform(rot, solve_translations_dense(n, p, t, c, rot))


def test_equals_synchronize_sparse_on_banded_graphs():
    g = torch.Generator().manual_seed(60)
    for n, window in [(2, 2), (9, 2), (40, 4), (70, 6)]:
        poses = trajectory(n, g)
        pairs = window_pairs(n, window)
        rel = noisy_relative(poses, pairs, 2.0, 0.03, g)
        conf = torch.rand(len(pairs), generator=g, dtype=torch.float64) + 0.1
        # Some edges given reversed, and one zero-confidence edge: both must not matter.
        flip = torch.rand(len(pairs), generator=g) < 0.3
        pairs_f = torch.where(flip[:, None], pairs.flip(1), pairs)
        rel_f = torch.where(flip[:, None, None], invert_transform(rel), rel)
        ours = synchronize_graph(n, pairs_f, rel_f, conf)
        assert ours.shape == (n, 4, 4) and ours.dtype == torch.float64
        assert torch.allclose(ours, synchronize_sparse(n, pairs, rel, conf), atol=1e-8, rtol=0)
        extra = torch.tensor([[0, n - 1]])
        zero = torch.zeros(1, dtype=torch.float64)
        padded = synchronize_graph(n, torch.cat([pairs, extra]), torch.cat([rel, rel[:1]]), torch.cat([conf, zero]))
        assert torch.allclose(padded, ours, atol=1e-10, rtol=0)


def test_equals_the_dense_solution_on_random_graphs_with_long_edges():
    g = torch.Generator().manual_seed(61)
    for n in (6, 15, 30):
        poses = random_poses(n, g)
        pairs = torch.cat([window_pairs(n, 3), _long_edges(n, n // 2, 3, g)])
        rel = noisy_relative(poses, pairs, 5.0, 0.05, g)
        conf = torch.rand(len(pairs), generator=g, dtype=torch.float64) + 0.05
        ours = synchronize_graph(n, pairs, rel, conf)
        assert torch.allclose(ours, _dense_reference(n, pairs, rel, conf), atol=1e-8, rtol=0)
        # Exact on consistent measurements.
        clean = relative_transforms(poses, pairs)
        assert torch.allclose(synchronize_graph(n, pairs, clean, conf), poses, atol=1e-9, rtol=0)


def test_symmetric_translations_are_the_least_squares_solution():
    g = torch.Generator().manual_seed(62)
    n = 20
    poses = trajectory(n, g)
    pairs = torch.cat([window_pairs(n, 4), _long_edges(n, 8, 4, g)])
    rel = noisy_relative(poses, pairs, 3.0, 0.03, g)
    conf = torch.rand(len(pairs), generator=g, dtype=torch.float64) + 0.1
    ours = synchronize_graph(n, pairs, rel, conf, symmetric_translations=True)
    rot = ours[:, :3, :3]
    # min sum_e c_e ||t_b - t_a - d_e||^2, d_e the average of the predictions from a and from b.
    p, t, c = canonical_edges(n, pairs, rel, conf)
    a, b = p[:, 0], p[:, 1]
    d = 0.5 * ((rot[a] @ t[:, :3, 3:])[..., 0] - (rot[b] @ invert_transform(t)[:, :3, 3:])[..., 0])
    design = torch.zeros(len(p), n, dtype=torch.float64)
    design[torch.arange(len(p)), b] = 1.0
    design[torch.arange(len(p)), a] = -1.0
    sw = c.sqrt()[:, None]
    free = torch.linalg.lstsq(sw * design[:, 1:], sw * d).solution
    assert torch.allclose(ours[1:, :3, 3], free, atol=1e-9)
    assert torch.allclose(rot, synchronize_graph(n, pairs, rel, conf)[:, :3, :3], atol=1e-12)


def test_connected_components_and_pair_residuals():
    pairs = torch.tensor([[5, 6], [0, 1], [3, 4], [1, 2], [6, 3]])
    labels = connected_components(8, pairs)
    assert labels.tolist() == [0, 0, 0, 1, 1, 1, 1, 2]  # view 7 has no edge: its own component
    assert connected_components(3, torch.zeros(0, 2, dtype=torch.long)).tolist() == [0, 1, 2]

    g = torch.Generator().manual_seed(63)
    poses = random_poses(6, g)
    pairs = torch.tensor([[0, 1], [4, 2], [3, 5]])
    axis = torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 0.6, 0.8]], dtype=torch.float64)
    angles = torch.tensor([0.0, 10.0, 90.0], dtype=torch.float64)
    shift = torch.tensor([[0.0, 0.0, 0.0], [0.3, 0.0, 0.4], [0.0, 0.0, 0.0]], dtype=torch.float64)
    turn = axis_angle_to_matrix(axis * torch.deg2rad(angles)[:, None])
    bad = make_transform(turn, torch.zeros(3, 3, dtype=torch.float64))
    measured = relative_transforms(poses, pairs) @ bad
    measured[:, :3, 3] += shift
    rot, trans = pair_residuals(poses, pairs, measured)
    assert torch.allclose(rot, angles, atol=1e-5)
    assert torch.allclose(trans, torch.tensor([0.0, 0.5, 0.0], dtype=torch.float64), atol=1e-12)


def _relative_geometry(poses):
    return relative_transforms(poses, torch.stack([torch.zeros(len(poses) - 1, dtype=torch.long),
                                                    torch.arange(1, len(poses))], 1))


def test_bridging_two_chains_keeps_their_internal_geometry():
    g = torch.Generator().manual_seed(64)
    poses = trajectory(30, g)
    chain = window_pairs(15, 2)
    pairs = torch.cat([chain, chain + 15])
    rel = noisy_relative(poses, pairs, 2.0, 0.03, g)
    conf = torch.rand(len(pairs), generator=g, dtype=torch.float64) + 0.2
    with pytest.raises(SynchronizationError, match="disconnected"):
        synchronize_graph(30, pairs, rel, conf)
    p, t, c, bridges = bridge_components(30, pairs, rel, conf)
    assert bridges == [(14, 15)] and len(p) == len(pairs) + 1
    assert torch.equal(t[-1], torch.eye(4, dtype=torch.float64))
    assert float(c[-1]) == pytest.approx(1e-3 * float(conf.min()))
    joint = synchronize_graph(30, p, t, c)
    k = len(chain)
    for views, sl in ((slice(0, 15), slice(0, k)), (slice(15, 30), slice(k, 2 * k))):
        alone = synchronize_graph(15, chain, rel[sl], conf[sl])
        assert torch.allclose(_relative_geometry(joint[views]), _relative_geometry(alone), atol=1e-6)


def test_bridging_windowed_components_interleaved_and_isolated_views():
    g = torch.Generator().manual_seed(65)
    # Components: A = 0-9 and 20-24 (a loop edge joins them), B = 10-19, C = 26-34; 25 is isolated.
    a_edges = torch.cat([window_pairs(10, 3), window_pairs(5, 3) + 20, torch.tensor([[9, 20]])])
    b_edges, c_edges = window_pairs(10, 3) + 10, window_pairs(9, 3) + 26
    pairs = torch.cat([a_edges, b_edges, c_edges])
    poses = trajectory(35, g)
    rel = noisy_relative(poses, pairs, 1.0, 0.02, g)
    conf = torch.rand(len(pairs), generator=g, dtype=torch.float64) + 0.2
    p, t, c, bridges = bridge_components(35, pairs, rel, conf)
    # A minimum spanning tree of the time gaps: A-B at (9, 10) (gap 1; (19, 20) ties), A-C at (24, 26).
    assert bridges == [(9, 10), (24, 26)]
    labels = connected_components(35, p).tolist()
    assert labels.count(labels[25]) == 1 and len(set(labels)) == 2  # view 25 is left alone
    # Solve without view 25 (renumber 26.. down by one).
    renumber = torch.arange(35) - (torch.arange(35) > 25).long()
    joint = synchronize_graph(34, renumber[p], t, c, symmetric_translations=True)
    # B hangs on A by one edge: its internal geometry is its own, exactly for the translations
    # (with symmetric_translations), to ~1e-4 deg for the rotations (the linear relaxation
    # anchors a component only softly through a weak bridge).
    sl = slice(len(a_edges), len(a_edges) + len(b_edges))
    alone = synchronize_graph(10, b_edges - 10, rel[sl], conf[sl], symmetric_translations=True)
    rot_err, trans_err = pose_errors(joint[10:20], alone)
    assert rot_err.max() < 0.01 and trans_err.max() < 1e-4
    # A, which holds the anchor, too. (With the default one-sided translation equations of
    # synchronize_sparse, B's net imbalance pushes A through the bridge: 4.6 mm here, whatever
    # the bridge's weight.)
    a_views = torch.tensor(list(range(10)) + list(range(20, 25)))
    index = torch.full((35,), -1, dtype=torch.long)
    index[a_views] = torch.arange(15)
    sl = slice(0, len(a_edges))
    alone = synchronize_graph(15, index[a_edges], rel[sl], conf[sl], symmetric_translations=True)
    rot_err, trans_err = pose_errors(joint[renumber[a_views]], alone)
    assert rot_err.max() < 0.01 and trans_err.max() < 1e-4


def _scrambled_components(n=30, split=15, seed=70):
    """Poses of two chains (0..split-1, split..n-1), each moved by its own arbitrary rigid motion."""
    g = torch.Generator().manual_seed(seed)
    truth = trajectory(n, g).double()
    moved = truth.clone()
    for views, axis in ((slice(0, split), [0.3, -1.0, 0.2]), (slice(split, n), [2.0, 0.5, -1.0])):
        motion = make_transform(axis_angle_to_matrix(torch.tensor(axis, dtype=torch.float64)),
                                torch.tensor([5.0, -40.0, 12.0], dtype=torch.float64) * axis[0])
        moved[views] = motion @ truth[views]
    labels = (torch.arange(n) >= split).long()
    return truth, moved, labels


def test_placed_component_starts_at_its_neighbour_and_keeps_its_shape():
    truth, moved, labels = _scrambled_components()
    placed = place_components(moved, labels, [(14, 15)], anchor=0, step="identity")
    assert torch.allclose(placed[:15], moved[:15])  # the anchor's component does not move
    assert torch.allclose(placed[15], placed[14], atol=1e-9)  # identity step: the bridge frame at its neighbour
    assert torch.allclose(_relative_geometry(placed[15:]), _relative_geometry(truth[15:]), atol=1e-9)


def test_constant_velocity_step_continues_the_last_registered_step():
    truth, moved, labels = _scrambled_components()
    placed = place_components(moved, labels, [(14, 15)], anchor=3)
    step = invert_transform(placed[13]) @ placed[14]
    assert torch.allclose(invert_transform(placed[14]) @ placed[15], step, atol=1e-9)
    # anchored on the later component, the earlier one is continued backwards from frame 15
    placed = place_components(moved, labels, [(14, 15)], anchor=20)
    assert torch.allclose(placed[15:], moved[15:])
    back = invert_transform(placed[16]) @ placed[15]
    assert torch.allclose(invert_transform(placed[15]) @ placed[14], back, atol=1e-9)
    # across a gap of 3 frames: three steps of the neighbour's rate, capped by max_velocity_frames
    gap_labels = labels.clone()
    gap_labels[15:18] = 2  # "unregistered" frames, not part of either component
    placed = place_components(moved, gap_labels, [(14, 18)], anchor=0)
    step = (invert_transform(placed[13]) @ placed[14]).numpy()
    np.testing.assert_allclose((invert_transform(placed[14]) @ placed[18]).numpy(), np.linalg.matrix_power(step, 4), atol=1e-9)
    capped = place_components(moved, gap_labels, [(14, 18)], anchor=0, max_velocity_frames=1)
    np.testing.assert_allclose((invert_transform(capped[14]) @ capped[18]).numpy(), step, atol=1e-9)
    # the same gap with the unregistered frames left out of the views: `frames` gives the time gap
    keep = torch.tensor([k for k in range(30) if not 15 <= k < 18])
    placed = place_components(moved[keep], labels[keep], [(14, 15)], anchor=0, frames=keep.numpy())
    np.testing.assert_allclose((invert_transform(placed[14]) @ placed[15]).numpy(), np.linalg.matrix_power(step, 4), atol=1e-9)
    with pytest.raises(ValueError, match="frames must be"):
        place_components(moved[keep], labels[keep], [(14, 15)], anchor=0, frames=keep.numpy()[::-1])


def test_place_components_rejects_bad_input():
    _, moved, labels = _scrambled_components()
    with pytest.raises(ValueError, match="step must be one of"):
        place_components(moved, labels, [(14, 15)], anchor=0, step="teleport")
    with pytest.raises(ValueError, match="labels must be"):
        place_components(moved, labels[:-1], [(14, 15)], anchor=0)
    three = labels.clone()
    three[25:] = 2
    with pytest.raises(ValueError, match="do not reach"):
        place_components(moved, three, [(25, 26)], anchor=0)


def test_component_bridges_match_bridge_components():
    pairs = torch.cat([window_pairs(10, 2), window_pairs(8, 2) + 12])
    conf = torch.ones(len(pairs), dtype=torch.float64)
    labels, bridges = component_bridges(20, pairs, conf)
    assert bridges == [(9, 12)] and labels[10] != labels[0] and labels[10] != labels[12]
    rel = torch.eye(4, dtype=torch.float64).expand(len(pairs), 4, 4)
    assert bridge_components(20, pairs, rel, conf)[3] == bridges


def _corrupt(rel, index, g):
    """Replace measurements by gross errors: rotation 20-180 deg, translation 0.5-2 m."""
    k = len(index)
    axis = torch.nn.functional.normalize(torch.randn(k, 3, generator=g, dtype=torch.float64), dim=1)
    angle = torch.deg2rad(20.0 + 160.0 * torch.rand(k, generator=g, dtype=torch.float64))
    direction = torch.nn.functional.normalize(torch.randn(k, 3, generator=g, dtype=torch.float64), dim=1)
    length = 0.5 + 1.5 * torch.rand(k, 1, generator=g, dtype=torch.float64)
    out = rel.clone()
    out[index] = rel[index] @ make_transform(axis_angle_to_matrix(axis * angle[:, None]), direction * length)
    return out


def _video_problem(seed, n, window, num_good_loops, num_bad_loops, num_bad_adjacent=0):
    g = torch.Generator().manual_seed(seed)
    poses = trajectory(n, g)
    win = window_pairs(n, window)
    loops = _long_edges(n, num_good_loops + num_bad_loops, window + 5, g)
    pairs = torch.cat([win, loops])
    rel = noisy_relative(poses, pairs, 0.5, 0.01, g)
    conf = 0.3 + 0.5 * torch.rand(len(pairs), generator=g, dtype=torch.float64)
    bad = list(range(len(win) + num_good_loops, len(pairs)))
    # Interior adjacent edges only: at the ends of a window-3 chain a view has just two edges,
    # and which of two disagreeing edges is wrong cannot be told.
    adjacent = (((win[:, 1] - win[:, 0]) == 1) & (win[:, 0] >= window) & (win[:, 1] < n - window)).nonzero()[:, 0]
    bad += adjacent[torch.randperm(len(adjacent), generator=g)[:num_bad_adjacent]].tolist()
    is_bad = torch.zeros(len(pairs), dtype=torch.bool)
    is_bad[bad] = True
    return poses, pairs, _corrupt(rel, torch.tensor(bad, dtype=torch.long), g), rel, conf, is_bad


@pytest.mark.parametrize("seed,num_bad", [(70, 2), (71, 3), (72, 5)])
def test_robust_sync_drops_wrong_loop_closures(seed, num_bad):
    n = 120
    poses, pairs, rel, clean_rel, conf, is_bad = _video_problem(seed, n, 4, 6, num_bad)
    reference = synchronize_graph(n, pairs[~is_bad], clean_rel[~is_bad], conf[~is_bad])
    naive = synchronize_graph(n, pairs, rel, conf)
    result = robust_synchronize(n, pairs, rel, conf)
    ref_rot, ref_trans = pose_errors(reference, poses)
    rot, trans = pose_errors(result.world_from_cam, poses)
    naive_rot, _ = pose_errors(naive, poses)
    assert naive_rot.mean() > 5 * ref_rot.mean()  # the wrong edges do hurt plain least squares
    assert rot.mean() < 1.5 * ref_rot.mean() and trans.mean() < 1.5 * ref_trans.mean()
    assert torch.equal(result.dropped, is_bad)
    assert (result.weights[is_bad] == 0).all() and (result.weights[~is_bad] > 0).all()
    assert (result.rotation_residual_deg[is_bad] > 10).all() and result.rotation_residual_deg[~is_bad].max() < 3
    assert result.translation_residual_m.shape == (len(pairs),) and 1 <= result.iterations <= 10


@pytest.mark.parametrize("window", [3, 5])
def test_robust_sync_catches_a_wrong_adjacent_edge(window):
    n = 60
    poses, pairs, rel, clean_rel, conf, is_bad = _video_problem(80 + window, n, window, 0, 0, num_bad_adjacent=1)
    result = robust_synchronize(n, pairs, rel, conf)
    assert torch.equal(result.dropped, is_bad)
    reference = synchronize_graph(n, pairs, clean_rel, conf)
    assert pose_errors(result.world_from_cam, poses)[0].mean() < 1.5 * pose_errors(reference, poses)[0].mean()


def test_robust_sync_keeps_a_clean_graph_and_never_disconnects():
    n = 80
    poses, pairs, rel, _, conf, _ = _video_problem(90, n, 4, 5, 0)
    result = robust_synchronize(n, pairs, rel, conf)
    # Round 1 admits the loop closures held back for lacking short cycles, round 2 changes nothing.
    assert not result.dropped.any() and result.iterations == 2
    plain_rot = pose_errors(synchronize_graph(n, pairs, rel, conf), poses)[0].mean()
    assert pose_errors(result.world_from_cam, poses)[0].mean() < 1.1 * plain_rot

    # Two windowed halves joined only by one wrong edge: it cannot be checked, so it stays.
    half = window_pairs(20, 3)
    pairs = torch.cat([half, half + 20, torch.tensor([[19, 20]]), torch.tensor([[0, 39]])])
    g = torch.Generator().manual_seed(91)
    poses = trajectory(40, g)
    rel = noisy_relative(poses, pairs, 0.5, 0.01, g)
    rel = _corrupt(rel, torch.tensor([len(pairs) - 2]), g)
    conf = torch.ones(len(pairs), dtype=torch.float64)
    conf[-1] = 0.0  # a zero-confidence edge is no edge: weight 0 and not "dropped"
    result = robust_synchronize(40, pairs, rel, conf)
    assert not result.dropped.any() and float(result.weights[-2]) > 0 and float(result.weights[-1]) == 0
    assert float(result.rotation_residual_deg[-2]) < 1e-3  # a bridge is fitted (all but) exactly
    with pytest.raises(SynchronizationError, match="disconnected"):
        robust_synchronize(40, pairs[:-2], rel[:-2], conf[:-2])
    with pytest.raises(ValueError):
        RobustSyncConfig(readmit_factor=5.0)


def test_verified_loop_closures_survive_a_drifting_chain() -> None:
    """Window edges with a consistent bias (their short cycles close) drift 30 deg over 600 views; exact loop
    closures half the sequence apart disagree with that drift and are held back for good, unless something
    else (the depth maps) verified them: then they enter the first solve and remove the drift."""
    g = torch.Generator().manual_seed(3)
    n = 600
    truth = random_walk_poses(n, g)
    window = [(i, i + d) for i in range(n) for d in (1, 2) if i + d < n]
    loops = [(i, i + 300) for i in range(0, 300, 10)]
    pairs = torch.tensor(window + loops)
    rel = relative_transforms(truth.double(), pairs)
    bias = axis_angle_to_matrix(torch.tensor([0.0, 0.0, math.radians(0.05)], dtype=torch.float64))
    span = (pairs[:, 1] - pairs[:, 0]).tolist()
    for k in range(len(window)):
        rel[k, :3, :3] = rel[k, :3, :3] @ torch.linalg.matrix_power(bias, span[k])
    noise = axis_angle_to_matrix(torch.randn(len(pairs), 3, generator=g, dtype=torch.float64) * math.radians(0.2))
    rel[:, :3, :3] = rel[:, :3, :3] @ noise
    rel[:, :3, 3] += torch.randn(len(pairs), 3, generator=g, dtype=torch.float64) * 0.005
    conf = torch.ones(len(pairs), dtype=torch.float64)
    verified = torch.zeros(len(pairs), dtype=torch.bool)
    verified[len(window):] = True

    def worst_position_error(result: RobustSyncResult) -> float:
        est = torch.linalg.inv(result.world_from_cam[0]) @ result.world_from_cam
        ref = torch.linalg.inv(truth[0].double()) @ truth.double()
        return float((est[:, :3, 3] - ref[:, :3, 3]).norm(dim=1).max())

    plain = robust_synchronize(n, pairs, rel, conf)
    trusted = robust_synchronize(n, pairs, rel, conf, verified=verified)
    assert bool(plain.dropped[len(window):].all())  # the failure the flag is for
    assert not bool(trusted.dropped[len(window):].any())
    assert worst_position_error(trusted) < 0.1 < 0.5 < worst_position_error(plain)
    with pytest.raises(SynchronizationError, match="verified must be"):
        robust_synchronize(n, pairs, rel, conf, verified=verified[:-1])
