"""Multi-view feature tracks from pairwise inlier matches.

A *node* is one keypoint of one frame, ``(frame, keypoint)``. Every inlier match of a registered pair
joins two nodes; tracks are connected groups of nodes (``scipy.sparse.csgraph.connected_components``, so
the work is vectorised C, not a Python loop over tens of thousands of matches). A group that holds two
different keypoints of the same frame says that one 3D point is seen at two places in one image: somewhere
in it a match is wrong.

Matches are linked by frame gap, shortest first (pairs 1 frame apart, then 2, 3-4, 5-8, ...): at each
level, the tracks its matches would join are joined unless the joined group would hold one frame twice;
then that group's tracks stay as they were. Linking everything at once and dropping each conflicting
component whole lost most observations on sequences matched over many pairs: on a 60-frame sequence
matched all-pairs, 1,332 of about 28,000 observations were left, 8 to 15 per frame, and the bundle adjustment
on them was worse than the synchronized poses (real_easy: 1.20 against 0.34 cm).

Shapes: ``O`` observations, ``T`` tracks, ``P`` pairs, ``M_p`` matches of pair ``p``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components


@dataclass
class Tracks:
    """Observations grouped into tracks, sorted by (track, frame).

    frame: [O] int32 frame index of each observation.
    keypoint: [O] int32 keypoint index within its frame.
    track: [O] int32 track id in 0..num_tracks-1; each track has at most one observation per frame.
    num_tracks: T.
    """

    frame: np.ndarray
    keypoint: np.ndarray
    track: np.ndarray
    num_tracks: int

    def __post_init__(self) -> None:
        self.frame = np.asarray(self.frame, dtype=np.int32)
        self.keypoint = np.asarray(self.keypoint, dtype=np.int32)
        self.track = np.asarray(self.track, dtype=np.int32)
        self.num_tracks = int(self.num_tracks)
        n = len(self.frame)
        if self.frame.shape != (n,) or self.keypoint.shape != (n,) or self.track.shape != (n,):
            raise ValueError(
                f"Tracks arrays must be 1-D of one length, got frame {self.frame.shape}, "
                f"keypoint {self.keypoint.shape}, track {self.track.shape}"
            )
        if n and (self.track.min() < 0 or self.track.max() >= self.num_tracks):
            raise ValueError(f"track ids must lie in 0..{self.num_tracks - 1}")

    def __len__(self) -> int:
        """O, the number of observations."""
        return len(self.frame)

    def lengths(self) -> np.ndarray:
        """[T] int64 number of observations (= frames) of each track."""
        return np.bincount(self.track, minlength=self.num_tracks)

    def select(self, track_mask: np.ndarray) -> Tracks:
        """The tracks where ``track_mask`` ([T] bool) is true, renumbered 0..T'-1 in their old order."""
        track_mask = np.asarray(track_mask, dtype=bool)
        if track_mask.shape != (self.num_tracks,):
            raise ValueError(f"track_mask must be [{self.num_tracks}] bool, got {track_mask.shape}")
        new_id = np.cumsum(track_mask) - 1
        keep = track_mask[self.track]
        return Tracks(self.frame[keep], self.keypoint[keep], new_id[self.track[keep]], int(track_mask.sum()))


def _gap_levels(max_gap: int) -> list[tuple[int, int]]:
    """Frame-gap ranges linked one after the other: 1, 2, 3-4, 5-8, ... up to ``max_gap``."""
    levels, low = [(1, 1)], 2
    while low <= max_gap:
        levels.append((low, 2 * low - 2 if low > 2 else 2))
        low = levels[-1][1] + 1
    return levels


def _merge(labels: np.ndarray, a: np.ndarray, b: np.ndarray, node_frame: np.ndarray) -> np.ndarray:
    """Join the tracks ``labels`` [nodes] that the node edges (a, b) [E] link, except in the joined groups that
    would hold two nodes of one frame: those keep their tracks as they were. -> new labels [nodes] (compact)."""
    num = int(labels.max()) + 1
    la, lb = labels[a], labels[b]
    other = la != lb
    if not other.any():
        return labels
    graph = coo_matrix((np.ones(int(other.sum()), np.int8), (la[other], lb[other])), shape=(num, num))
    _, group = connected_components(graph, directed=False)
    node_group = group[labels]
    span = int(node_frame.max()) + 1
    frames_per_group = np.bincount(np.unique(node_group.astype(np.int64) * span + node_frame) // span,
                                   minlength=int(group.max()) + 1)
    conflict = np.bincount(node_group, minlength=len(frames_per_group)) > frames_per_group
    # a conflicting group keeps its old tracks (numbered after the groups, so ids stay unique)
    merged = np.where(conflict[node_group], len(frames_per_group) + labels, node_group)
    return np.unique(merged, return_inverse=True)[1]


def _link_by_gap(a: np.ndarray, b: np.ndarray, gap: np.ndarray, node_frame: np.ndarray, num_nodes: int) -> np.ndarray:
    """[nodes] track label of each node: matches linked from the shortest frame gap up (1, 2, 3-4, 5-8, ...;
    why: the module docstring). A wrong match can only block the joins of its own level in its own group, so
    the tracks of the shorter gaps, which almost never conflict (consecutive frames with one-to-one matches
    form chains), stay."""
    labels = np.arange(num_nodes)
    for low, high in _gap_levels(int(gap.max())):
        level = (gap >= low) & (gap <= high)
        if level.any():
            labels = _merge(labels, a[level], b[level], node_frame)
    return labels


def build_tracks(
    pair_frames: np.ndarray,
    pair_matches: Sequence[np.ndarray],
    min_length: int = 2,
) -> Tracks:
    """Link pairwise matches into tracks.

    Args:
        pair_frames: [P x 2] int (i, j) frame indices of each registered pair, i != j.
        pair_matches: P arrays [M_p x 2] int, the inlier matches of pair p: keypoint ka of frame i and
            keypoint kb of frame j.
        min_length: keep tracks seen in at least this many frames.

    Returns:
        Tracks sorted by (track, frame); track ids are numbered by each track's first node in
        (frame, keypoint) order, so the result does not depend on the order of the pairs.
        Components with two different keypoints in one frame are dropped.

    Raises:
        ValueError: shapes disagree, a pair joins a frame to itself, or an index is negative.
    """
    pair_frames = np.asarray(pair_frames, dtype=np.int64)
    if pair_frames.size == 0:
        pair_frames = pair_frames.reshape(0, 2)
    if pair_frames.ndim != 2 or pair_frames.shape[1] != 2:
        raise ValueError(f"pair_frames must be [P x 2], got {pair_frames.shape}")
    if len(pair_matches) != len(pair_frames):
        raise ValueError(f"{len(pair_frames)} pairs but {len(pair_matches)} match arrays")
    if np.any(pair_frames[:, 0] == pair_frames[:, 1]):
        bad = int(np.flatnonzero(pair_frames[:, 0] == pair_frames[:, 1])[0])
        raise ValueError(f"pair {bad} matches frame {pair_frames[bad, 0]} with itself")
    if np.any(pair_frames < 0):
        raise ValueError("frame indices must be non-negative")

    matches = []
    for p, m in enumerate(pair_matches):
        m = np.asarray(m, dtype=np.int64)
        if m.size == 0:
            continue
        if m.ndim != 2 or m.shape[1] != 2:
            raise ValueError(f"pair_matches[{p}] must be [M x 2], got {m.shape}")
        if m.min() < 0:
            raise ValueError(f"pair_matches[{p}] has a negative keypoint index")
        matches.append((p, m))
    empty = Tracks(np.zeros(0, np.int32), np.zeros(0, np.int32), np.zeros(0, np.int32), 0)
    if not matches:
        return empty

    counts = np.array([len(m) for _, m in matches])
    pair_of = np.repeat(np.array([p for p, _ in matches]), counts)
    kk = np.concatenate([m for _, m in matches])  # [M x 2]
    fa, fb = pair_frames[pair_of, 0], pair_frames[pair_of, 1]
    max_key = int(kk.max()) + 1
    # One int64 key per node; np.unique gives compact node ids sorted by (frame, keypoint).
    keys = np.concatenate([fa * max_key + kk[:, 0], fb * max_key + kk[:, 1]])
    node_keys, node_of = np.unique(keys, return_inverse=True)
    num_nodes = len(node_keys)
    node_frame = node_keys // max_key
    node_kp = node_keys % max_key
    gap = np.abs(fb - fa)
    comp = _link_by_gap(node_of[:len(kk)], node_of[len(kk):], gap, node_frame, num_nodes)
    num_comp = int(comp.max()) + 1
    nodes_per_comp = np.bincount(comp, minlength=num_comp)
    good = nodes_per_comp >= min_length  # every component holds at most one node per frame by construction

    keep = good[comp]
    # Renumber kept components by their first node (nodes are in (frame, keypoint) order).
    first_node = np.full(num_comp, num_nodes, dtype=np.int64)
    np.minimum.at(first_node, comp, np.arange(num_nodes))
    kept_comps = np.flatnonzero(good)
    order = kept_comps[np.argsort(first_node[kept_comps], kind="stable")]
    new_id = np.full(num_comp, -1, dtype=np.int64)
    new_id[order] = np.arange(len(order))

    track = new_id[comp[keep]]
    frame = node_frame[keep]
    kp = node_kp[keep]
    sort = np.lexsort((frame, track))
    return Tracks(frame[sort], kp[sort], track[sort], len(order))
