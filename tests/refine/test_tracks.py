"""build_tracks: (frame, keypoint) nodes linked from the shortest frame gap up, conflicting joins refused,
min_length, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from stages.refine import Tracks, build_tracks


def _as_sets(tracks: Tracks) -> set[frozenset[tuple[int, int]]]:
    """Each track as a set of (frame, keypoint) nodes."""
    out = set()
    for t in range(tracks.num_tracks):
        sel = tracks.track == t
        out.add(frozenset(zip(tracks.frame[sel].tolist(), tracks.keypoint[sel].tolist())))
    return out


def test_chains_across_pairs_merge() -> None:
    pairs = np.array([[0, 1], [1, 2], [2, 3], [0, 1]])
    matches = [np.array([[5, 7], [1, 1]]), np.array([[7, 3]]), np.array([[3, 9]]), np.array([[2, 2]])]
    tracks = build_tracks(pairs, matches)
    assert _as_sets(tracks) == {
        frozenset({(0, 5), (1, 7), (2, 3), (3, 9)}),
        frozenset({(0, 1), (1, 1)}),
        frozenset({(0, 2), (1, 2)}),
    }
    assert tracks.num_tracks == 3 and len(tracks) == 8
    assert tracks.frame.dtype == np.int32 and tracks.keypoint.dtype == np.int32 and tracks.track.dtype == np.int32
    # Sorted by (track, frame); ids numbered by each track's first (frame, keypoint) node.
    assert np.all(np.diff(tracks.track) >= 0)
    assert tracks.track[(tracks.frame == 0) & (tracks.keypoint == 1)][0] == 0
    assert tracks.track[(tracks.frame == 0) & (tracks.keypoint == 5)][0] == 2


def test_a_conflicting_join_is_refused_and_the_tracks_stay() -> None:
    # 0:5 - 1:7 - 2:3, and a gap-2 pair 0:5 - 2:4: frame 2 would hold keypoints 3 and 4 in one track.
    pairs = np.array([[0, 1], [1, 2], [0, 2], [1, 2]])
    matches = [np.array([[5, 7], [6, 8]]), np.array([[7, 3], [8, 1]]), np.array([[5, 4]]), np.zeros((0, 2), int)]
    tracks = build_tracks(pairs, matches)
    assert _as_sets(tracks) == {frozenset({(0, 5), (1, 7), (2, 3)}), frozenset({(0, 6), (1, 8), (2, 1)})}


def test_a_conflict_of_short_gaps_drops_only_its_own_join() -> None:
    # Consecutive pairs would join 0:0 - 1:0 - 2:0 and 1:0 - 2:1 (frame 2 twice): that level's join of the
    # group is refused, the other chain and the gap-2 join of its own track stay.
    pairs = np.array([[0, 1], [1, 2], [1, 2], [0, 2]])
    matches = [np.array([[0, 0], [1, 1]]), np.array([[0, 0], [1, 2]]), np.array([[0, 1]]), np.array([[1, 2]])]
    tracks = build_tracks(pairs, matches)
    assert _as_sets(tracks) == {frozenset({(0, 1), (1, 1), (2, 2)})}


def test_min_length_filters_short_tracks() -> None:
    pairs = np.array([[0, 1], [1, 2], [3, 4]])
    matches = [np.array([[0, 0]]), np.array([[0, 0]]), np.array([[1, 1]])]
    assert build_tracks(pairs, matches, min_length=2).num_tracks == 2
    three = build_tracks(pairs, matches, min_length=3)
    assert _as_sets(three) == {frozenset({(0, 0), (1, 0), (2, 0)})}


def test_result_does_not_depend_on_pair_order_or_direction() -> None:
    rng = np.random.default_rng(3)
    pairs = np.array([[i, i + d] for i in range(10) for d in (1, 2)])
    matches = [rng.integers(0, 30, size=(15, 2)) for _ in pairs]
    a = build_tracks(pairs, matches)
    order = rng.permutation(len(pairs))
    flipped = build_tracks(pairs[order][:, ::-1], [matches[i][:, ::-1] for i in order])
    np.testing.assert_array_equal(a.frame, flipped.frame)
    np.testing.assert_array_equal(a.keypoint, flipped.keypoint)
    np.testing.assert_array_equal(a.track, flipped.track)


def test_large_random_matches_recover_the_true_points() -> None:
    """100 frames, ~40 k matches of keypoints that see known 3D points: every track is one point."""
    rng = np.random.default_rng(0)
    num_frames, num_points, per_frame = 100, 3000, 400
    point_of = []  # point_of[f][k] = 3D point seen by keypoint k of frame f
    for f in range(num_frames):
        centre = f * num_points // num_frames
        point_of.append(rng.permutation(np.arange(centre, centre + per_frame) % num_points))
    pairs, matches = [], []
    for i in range(num_frames):
        for d in (1, 2, 5):
            j = i + d
            if j >= num_frames:
                continue
            inverse = np.full(num_points, -1)
            inverse[point_of[j]] = np.arange(per_frame)
            kb = inverse[point_of[i]]
            ka = np.flatnonzero(kb >= 0)
            keep = rng.random(len(ka)) < 0.8  # not every match is found
            pairs.append((i, j))
            matches.append(np.stack([ka[keep], kb[ka[keep]]], 1))
    tracks = build_tracks(np.array(pairs), matches)
    assert sum(len(m) for m in matches) > 40_000
    seen = np.array([point_of[f][k] for f, k in zip(tracks.frame, tracks.keypoint)])
    for t in range(0, tracks.num_tracks, 37):  # spot-check
        assert len(np.unique(seen[tracks.track == t])) == 1
    # Each 3D point lands in one track at most once per frame.
    assert len(np.unique(tracks.track.astype(np.int64) * num_frames + tracks.frame)) == len(tracks)


def test_wrong_matches_of_wide_pairs_do_not_break_up_the_tracks() -> None:
    """40 frames matched all pairs (as a short sequence is), 2% of the matches wrong: most observations stay in
    tracks, and the tracks are of one point almost everywhere. Linking all matches at once and dropping every
    component with two keypoints of one frame kept almost none of them."""
    rng = np.random.default_rng(1)
    num_frames, num_points, per_frame = 40, 600, 300
    point_of = [rng.permutation(np.arange(num_points))[:per_frame] for _ in range(num_frames)]
    pairs, matches = [], []
    for i in range(num_frames):
        for j in range(i + 1, num_frames):
            inverse = np.full(num_points, -1)
            inverse[point_of[j]] = np.arange(per_frame)
            kb = inverse[point_of[i]]
            ka = np.flatnonzero(kb >= 0)
            m = np.stack([ka, kb[ka]], 1)
            wrong = rng.random(len(m)) < 0.02
            m[wrong, 1] = rng.integers(0, per_frame, int(wrong.sum()))  # may break the one-to-one matching too
            pairs.append((i, j))
            matches.append(m)
    tracks = build_tracks(np.array(pairs), matches)
    observed = sum(len(np.unique(np.concatenate([m[:, 0] for (i, _), m in zip(pairs, matches) if i == f] +
                                                [m[:, 1] for (_, j), m in zip(pairs, matches) if j == f])))
                   for f in range(num_frames))
    assert len(tracks) > 0.8 * observed
    seen = np.array([point_of[f][k] for f, k in zip(tracks.frame, tracks.keypoint)])
    pure = [np.bincount(seen[tracks.track == t]).max() / np.sum(tracks.track == t) for t in range(tracks.num_tracks)]
    assert np.mean(pure) > 0.95
    assert len(np.unique(tracks.track.astype(np.int64) * num_frames + tracks.frame)) == len(tracks)


def test_empty_and_invalid_inputs() -> None:
    empty = build_tracks(np.zeros((0, 2), int), [])
    assert empty.num_tracks == 0 and len(empty) == 0
    assert build_tracks(np.array([[0, 1]]), [np.zeros((0, 2), int)]).num_tracks == 0
    with pytest.raises(ValueError, match="itself"):
        build_tracks(np.array([[2, 2]]), [np.array([[0, 1]])])
    with pytest.raises(ValueError, match="match arrays"):
        build_tracks(np.array([[0, 1]]), [])
    with pytest.raises(ValueError, match=r"\[M x 2\]"):
        build_tracks(np.array([[0, 1]]), [np.array([1, 2, 3])])
    with pytest.raises(ValueError, match="negative"):
        build_tracks(np.array([[0, 1]]), [np.array([[-1, 2]])])


def test_select_renumbers_tracks() -> None:
    tracks = build_tracks(np.array([[0, 1], [1, 2]]), [np.array([[0, 0], [1, 1], [2, 2]]), np.array([[0, 0]])])
    assert tracks.num_tracks == 3
    sub = tracks.select(np.array([False, True, True]))
    assert sub.num_tracks == 2 and set(sub.track.tolist()) == {0, 1}
    assert len(sub) == len(tracks) - np.sum(tracks.track == 0)
    with pytest.raises(ValueError):
        tracks.select(np.array([True]))
