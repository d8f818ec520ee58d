"""The sync stage for one sequence: robust global synchronization, pose-based loop closures, GART, again.

1. Robust synchronization of the accepted pairs of the match stage (sparse solver, iterative
   re-weighting and dropping of inconsistent pairs). Frames no pair registered are left out and later
   posed by interpolation; several components are each synchronized on their own, then placed rigidly
   next to each other across their bridges (``syncmatch.place_components``) and reported.
2. Loop candidates from the estimated cameras: frames far apart in time whose cameras stand close
   together and look the same way (bounded per frame), registered from their features.
3. GART (the paper's refinement step): every candidate pair is matched again with
   D = D_cos + lambda * ||x_i - x_j|| on world coordinates from the current poses, registered, and the
   graph synchronized again; one step per lambda of ``gart_schedule``.

Before every solve, pairs more than ``short_span`` frames apart are checked against their depth maps
(:mod:`.depth_witness`): those the depth maps contradict are rejected, those they confirm are verified.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import torch

from stages.common.feature_store import FeatureStore
from stages.common.poses import interpolate_missing
from stages.common.registration import PairRegistration, RegistrationConfig, register_pairs
import syncmatch

from .config import SyncStageConfig  # defined there (no torch); re-exported
from .depth_witness import DEPTH_REJECTION, DepthWitness, agreement_threshold, witness_long_pairs

log = logging.getLogger("syncpose.sync")


@dataclass
class Graph:
    """Accepted pairs: (i, j) [E x 2], cam_i_from_cam_j [E x 4 x 4], confidence [E]; verified [E] bool (None:
    none): pairs their depth maps confirm (stages.sync.depth_witness)."""

    pairs: np.ndarray
    transforms: np.ndarray
    confidence: np.ndarray
    verified: np.ndarray | None = None

    @classmethod
    def from_registrations(cls, regs: list[PairRegistration], verified: np.ndarray | None = None) -> Graph:
        """verified: [R] bool per registration (None: none verified)."""
        good = [k for k, r in enumerate(regs) if r.accepted and r.confidence > 0]
        return cls(np.array([[regs[k].i, regs[k].j] for k in good], dtype=np.int64).reshape(-1, 2),
                   np.array([regs[k].cam_i_from_cam_j for k in good], dtype=np.float64).reshape(-1, 4, 4),
                   np.array([regs[k].confidence for k in good], dtype=np.float64),
                   None if verified is None else np.asarray(verified, dtype=bool)[good])


@dataclass
class Solution:
    """Poses of every frame (NaN where no pose) with what made them; ``dropped`` [E] edges of the graph."""

    world_from_cam: np.ndarray
    registered: np.ndarray  # [N] bool: part of a synchronized component
    bridged: np.ndarray  # [N] bool: in a component placed next to the largest across a bridge
    dropped: np.ndarray
    rotation_residual_deg: np.ndarray
    translation_residual_m: np.ndarray
    components: int


def solve(num_frames: int, graph: Graph, config: SyncStageConfig) -> Solution:
    """Synchronize the frames that have at least one edge; isolated frames left out.

    A graph of several components is solved one component at a time (each robustly, on its own
    edges), then the components are placed rigidly across their bridges, starting from the largest:
    no weak edge joins them in a solve, so one component's inconsistencies cannot move another.
    """
    nodes = np.unique(graph.pairs.reshape(-1)) if len(graph.pairs) else np.zeros(0, np.int64)
    poses = np.full((num_frames, 4, 4), np.nan)
    registered = np.zeros(num_frames, bool)
    bridged = np.zeros(num_frames, bool)
    num_edges = len(graph.pairs)
    if len(nodes) < 2:
        return Solution(poses, registered, bridged, np.zeros(num_edges, bool), np.zeros(num_edges), np.zeros(num_edges), 0)
    local = np.full(num_frames, -1, np.int64)
    local[nodes] = np.arange(len(nodes))
    pairs = torch.from_numpy(local[graph.pairs])
    transforms = torch.from_numpy(graph.transforms)
    conf = torch.from_numpy(graph.confidence)
    verified = np.zeros(num_edges, bool) if graph.verified is None else graph.verified
    labels, bridges = syncmatch.component_bridges(len(nodes), pairs, conf)
    components = int(labels.max()) + 1
    sizes = np.bincount(labels)
    dropped = np.zeros(num_edges, bool)
    world = np.tile(np.eye(4), (len(nodes), 1, 1))
    ends = labels[pairs.numpy()]
    for c in range(components):
        members = np.flatnonzero(labels == c)
        if len(members) < 2:  # a frame whose only pairs have zero confidence: interpolated later
            continue
        edges = np.flatnonzero((ends[:, 0] == c) & (ends[:, 1] == c))
        sub = np.full(len(nodes), -1, np.int64)
        sub[members] = np.arange(len(members))
        c_pairs = torch.from_numpy(sub[pairs[edges].numpy()])
        c_trans, c_conf = transforms[edges], conf[edges].clone()
        c_verified = verified[edges]
        beyond_gate, beyond_drift = _long_edges_against_short(len(members), c_pairs, c_trans, c_conf, config)
        rejected = (beyond_gate & ~c_verified) | beyond_drift
        if (beyond_drift & c_verified).any():
            log.info("%d long pairs that their depth maps verify are off the short-pair solution by more than "
                     "drift; not used", int((beyond_drift & c_verified).sum()))
        if rejected.any():
            c_conf[torch.from_numpy(rejected)] = 0.0
            log.info("%d of %d long pairs disagree with the short-pair solution; not used", int(rejected.sum()), len(edges))
        result = syncmatch.robust_synchronize(len(members), c_pairs, c_trans, c_conf, config.robust(),
                                              verified=torch.from_numpy(c_verified))
        world[members] = result.world_from_cam.numpy()
        dropped[edges] = result.dropped.numpy() | rejected
    solved = sizes[labels] >= 2
    if not solved.any():
        return Solution(poses, registered, bridged, dropped, np.zeros(num_edges), np.zeros(num_edges), 0)
    largest = int(np.argmax(sizes))
    if bridges:
        bridged[nodes[solved & (labels != largest)]] = True
        anchor = int(np.flatnonzero(labels == largest)[0])
        world = syncmatch.place_components(torch.from_numpy(world), labels, bridges, anchor, config.bridge_step,
                                           config.bridge_velocity_frames, frames=nodes).numpy()
        log.info("%d components placed across %d bridges (%s)", len(bridges) + 1, len(bridges), config.bridge_step)
    first = int(np.flatnonzero(solved)[0])
    world = np.linalg.inv(world[first])[None] @ world  # the first registered frame at the identity, as before
    # Residuals against the final poses (within a component the same as its own solve's; edges between
    # components, all of zero confidence, show how well the placement agrees with them).
    rot, trans = syncmatch.pair_residuals(torch.from_numpy(world), pairs, transforms)
    poses[nodes[solved]] = world[solved]
    registered[nodes[solved]] = True
    return Solution(poses, registered, bridged, dropped, rot.numpy(), trans.numpy(), int(sizes[sizes >= 2].size))


def _long_edges_against_short(num_views: int, pairs: torch.Tensor, transforms: torch.Tensor, conf: torch.Tensor,
                              config: SyncStageConfig) -> tuple[np.ndarray, np.ndarray]:
    """Long edges (span > short_span) that the robust solution of the short edges contradicts: ([E] bool
    beyond ``long_max_*``, [E] bool turned by more than ``verified_max_rotation_deg``, more than drift of that
    solution explains).

    Only when the short edges alone connect every view (the robust solve needs a connected graph; a graph
    of several components is joined by bridges later); otherwise nothing is rejected.
    """
    span = (pairs[:, 1] - pairs[:, 0]).abs()
    none = np.zeros(len(pairs), bool)
    if config.short_span is None or not bool((span > config.short_span).any()):
        return none, none
    short = (span <= config.short_span) & (conf > 0)
    if int(syncmatch.connected_components(num_views, pairs[short]).max()) != 0:
        return none, none
    base = syncmatch.robust_synchronize(num_views, pairs[short], transforms[short], conf[short], config.robust())
    rot, trans = (v.numpy() for v in syncmatch.pair_residuals(base.world_from_cam, pairs, transforms))
    long = (span > config.short_span).numpy()
    gate = (rot > config.long_max_rotation_deg) | (trans > config.long_max_translation_m)
    drift = rot > config.verified_max_rotation_deg
    return gate & long, drift & long


def pose_loop_candidates(world_from_cam: np.ndarray, registered: np.ndarray, known: set[tuple[int, int]],
                         config: SyncStageConfig) -> np.ndarray:
    """Frames far apart in time whose cameras are close and look alike; at most ``loop_per_frame`` each.

    -> [P x 2] int64 (i < j), none of them in ``known``
    """
    from scipy.spatial import cKDTree

    idx = np.flatnonzero(registered)
    if len(idx) < 2 or config.loop_per_frame <= 0:
        return np.zeros((0, 2), np.int64)
    centres = world_from_cam[idx, :3, 3]
    axes = world_from_cam[idx, :3, 2]
    cos_limit = np.cos(np.radians(config.loop_max_angle_deg))
    near = cKDTree(centres).query_pairs(r=config.loop_max_distance_m, output_type="ndarray")  # [Q x 2] a < b
    near = np.concatenate([near, near[:, ::-1]]).astype(np.int64)  # each frame picks among its own neighbours
    i, j = idx[near[:, 0]], idx[near[:, 1]]
    lo, hi = np.minimum(i, j), np.maximum(i, j)
    keep = np.abs(i - j) >= config.loop_min_gap
    if known:
        known_keys = np.array([a * (int(idx[-1]) + 1) + b for a, b in known if 0 <= a <= b <= idx[-1]], np.int64)
        keep &= ~np.isin(lo * (int(idx[-1]) + 1) + hi, known_keys)
    near, i, j, lo, hi = near[keep], i[keep], j[keep], lo[keep], hi[keep]
    cos = np.einsum("pk,pk->p", axes[near[:, 0]], axes[near[:, 1]])
    keep = cos >= cos_limit
    near, i, j, lo, hi, cos = near[keep], i[keep], j[keep], lo[keep], hi[keep], cos[keep]
    if not len(near):
        return np.zeros((0, 2), np.int64)
    score = np.linalg.norm(centres[near[:, 0]] - centres[near[:, 1]], axis=1) + (1 - cos)
    order = np.lexsort((j, score, i))  # per frame i: closest and best aligned first, ties by frame
    i, lo, hi = i[order], lo[order], hi[order]
    rank = np.arange(len(i)) - np.searchsorted(i, i, side="left")
    chosen = rank < config.loop_per_frame
    return np.unique(np.stack([lo[chosen], hi[chosen]], axis=1), axis=0)


def predicted_overlap(store: FeatureStore, world_from_cam: np.ndarray, cameras: np.ndarray, pairs: np.ndarray,
                      samples: int = 64) -> np.ndarray:
    """Share of frame j's keypoints that the poses put in front of camera i and inside its image, and
    the reverse; the smaller of the two per pair. A pair that cannot overlap is not worth matching.

    world_from_cam: [N x 4 x 4], cameras: [N x 6] (width, height, fx, fy, cx, cy), pairs: [P x 2] -> [P]
    """
    out = np.zeros(len(pairs))
    if len(pairs) == 0:
        return out
    picks = {}
    for f in np.unique(pairs):
        pts = store.frame_points(int(f)).astype(np.float64)
        step = max(1, len(pts) // samples)
        picks[int(f)] = pts[::step][:samples]
    cam_from_world = np.linalg.inv(world_from_cam)
    for p, (i, j) in enumerate(pairs.tolist()):
        shares = []
        for a, b in ((i, j), (j, i)):
            pts = picks[b]
            if len(pts) == 0:
                shares.append(0.0)
                continue
            rel = cam_from_world[a] @ world_from_cam[b]
            x = pts @ rel[:3, :3].T + rel[:3, 3]
            w, h, fx, fy, cx, cy = cameras[a]
            z = np.where(x[:, 2] > 1e-3, x[:, 2], np.nan)
            u, v = fx * x[:, 0] / z + cx, fy * x[:, 1] / z + cy
            inside = (x[:, 2] > 1e-3) & (u > -0.5) & (u < w - 0.5) & (v > -0.5) & (v < h - 0.5)
            shares.append(float(inside.mean()))
        out[p] = min(shares)
    return out


@dataclass
class SyncOutcome:
    world_from_cam: np.ndarray  # [N x 4 x 4] every frame
    pose_kind: list[str]  # [N] registered / interpolated / bridged
    frame_confidence: np.ndarray  # [N]
    registrations: list[PairRegistration]  # the final (GART) registrations
    kinds: list[str]
    stats: dict


def synchronize_sequence(store: FeatureStore, timestamps: np.ndarray, cameras: np.ndarray, regs: list[PairRegistration],
                         kinds: list[str], registration: RegistrationConfig, config: SyncStageConfig, seed: int = 0,
                         witness: DepthWitness | None = None) -> SyncOutcome:
    """Robust sync -> pose-based loops -> GART steps -> poses for every frame (see module docstring).

    cameras: [N x 6] (width, height, fx, fy, cx, cy) per frame; witness: the sequence's depth maps, which
    check every long pair before each solve (None: no depth check).
    """
    n = store.num_frames
    check = witness is not None and config.depth_check_min_agreement > 0
    min_span = config.short_span if config.short_span is not None else 0
    threshold, reference = config.depth_check_min_agreement, None
    if check and min_span > 0:
        threshold, reference = agreement_threshold(regs, witness, min_span, config.depth_check_min_agreement,
                                                   config.depth_check_margin)

    def checked(regs: list[PairRegistration]) -> tuple[list[PairRegistration], Graph]:
        if not check:
            return regs, Graph.from_registrations(regs)
        regs, verified = witness_long_pairs(regs, witness, min_span, threshold)
        return regs, Graph.from_registrations(regs, verified)

    regs, graph = checked(regs)
    solution = solve(n, graph, config)
    loops_proposed = 0
    candidates = {(r.i, r.j): k for r, k in zip(regs, kinds)}
    if n >= config.loop_min_frames and solution.registered.sum() >= 2:
        loops = pose_loop_candidates(solution.world_from_cam, solution.registered, set(candidates), config)
        if len(loops):
            loops = loops[predicted_overlap(store, solution.world_from_cam, cameras, loops) >= config.min_overlap]
        if len(loops):
            # Proposed from the poses, so matched the GART way straight away (and not again below).
            lam = config.gart_schedule[0] if config.gart_schedule else 0.0
            new = register_pairs(store, loops, registration, solution.world_from_cam, lam, seed=seed + 7)
            loops_proposed = len(new)
            kinds = kinds + ["loop"] * len(new)
            regs, graph = checked(regs + new)
            solution = solve(n, graph, config)
    items = list(zip(regs, kinds))
    for step, lam in enumerate(config.gart_schedule):
        usable = [k for k, (r, kind) in enumerate(items) if (kind != "loop" or step > 0)
                  and solution.registered[r.i] and solution.registered[r.j] and store.counts[r.i] and store.counts[r.j]]
        if usable:  # pairs the poses say cannot overlap would only waste time (accepted ones are kept)
            pairs = np.array([[items[k][0].i, items[k][0].j] for k in usable], dtype=np.int64)
            overlap = predicted_overlap(store, solution.world_from_cam, cameras, pairs)
            usable = [k for k, o in zip(usable, overlap) if o >= config.min_overlap]
        if not usable:
            break
        pairs = np.array([[items[k][0].i, items[k][0].j] for k in usable], dtype=np.int64)
        again = register_pairs(store, pairs, registration, solution.world_from_cam, lam, seed=seed + 100 + step)
        for k, fresh in zip(usable, again):
            old, kind = items[k]
            if fresh.accepted or not old.accepted:  # a pair GART cannot register keeps its earlier result
                items[k] = (fresh, kind)
        fresh_regs, graph = checked([r for r, _ in items])
        items = [(r, kind) for r, (_, kind) in zip(fresh_regs, items)]
        solution = solve(n, graph, config)
    regs = [r for r, _ in items]
    kinds = [k for _, k in items]
    rejected_by_depth = sum(bool(r.reason and r.reason.startswith(DEPTH_REJECTION)) for r in regs) if check else None
    if check:
        log.info("depth check: %d long pairs rejected (fewer than %.0f%% of depth pixels agree; the short pairs' "
                 "median %s)", rejected_by_depth, 100 * threshold, "n/a" if reference is None else f"{reference:.0%}")
    graph = Graph.from_registrations(regs)
    poses, kind = fill_unregistered(solution, timestamps)
    degree = np.zeros(n)
    count = np.zeros(n, np.int64)
    keep = ~solution.dropped if len(solution.dropped) == len(graph.pairs) else np.ones(len(graph.pairs), bool)
    for (i, j), c in zip(graph.pairs[keep], graph.confidence[keep]):
        degree[i] += c
        degree[j] += c
        count[i] += 1
        count[j] += 1
    confidence = np.where(np.array(kind) == "interpolated", 0.0, np.minimum(1.0, degree))
    breaks = np.zeros(0, np.int64)
    if min_span > 0 and len(solution.rotation_residual_deg) == len(graph.pairs):
        breaks = short_pair_breaks(n, graph.pairs, solution.rotation_residual_deg, solution.translation_residual_m,
                                   min_span, config.long_max_rotation_deg, config.long_max_translation_m)
        if len(breaks):
            log.warning("the synchronized poses contradict every short pair across %d frame boundaries (first: "
                        "frames %d | %d)", len(breaks), breaks[0], breaks[0] + 1)
    rot = solution.rotation_residual_deg[keep] if keep.any() else np.zeros(0)
    trans = solution.translation_residual_m[keep] if keep.any() else np.zeros(0)
    loop_kinds = {"loop", "retrieval"}
    min_pairs = max(1, min(config.min_pairs, n - 1))  # a 2-frame sequence has one pair per frame at most
    stats = {
        "num_frames": n,
        "min_pairs": min_pairs,
        "share_with_min_pairs": float((count >= min_pairs).mean()) if n else 0.0,
        "median_residual_m": float(np.median(trans)) if len(trans) else None,
        "median_residual_deg": float(np.median(rot)) if len(rot) else None,
        "loops_proposed": loops_proposed + sum(k == "retrieval" for k in kinds),
        "loops_accepted": sum(r.accepted and k in loop_kinds for r, k in zip(regs, kinds)),
        "loops_rejected": sum((not r.accepted) and k in loop_kinds for r, k in zip(regs, kinds)),
        "pairs_dropped_by_sync": int(solution.dropped.sum()),
        "pairs_rejected_by_depth": rejected_by_depth,
        "depth_check_threshold": threshold if check else None,
        "short_pair_depth_agreement": reference,
        "components": int(solution.components),
        "frames_interpolated": int(sum(k == "interpolated" for k in kind)),
        "short_pair_breaks": int(len(breaks)) if min_span > 0 else None,
        "first_short_pair_break": int(breaks[0]) if len(breaks) else None,
    }
    return SyncOutcome(poses, kind, confidence, regs, kinds, stats)


def short_pair_breaks(num_frames: int, pairs: np.ndarray, rotation_deg: np.ndarray, translation_m: np.ndarray,
                      max_span: int, max_deg: float, max_m: float) -> np.ndarray:
    """Frame boundaries k (between frames k and k + 1) that accepted pairs at most ``max_span`` apart cross, none of
    which agrees with the poses within ``max_deg`` / ``max_m`` (their residuals against the final solution): the
    trajectory breaks there against the video's own neighbouring frames. A stretch turned by consistent wrong long
    pairs shows as two such breaks (sparse_easy before the verified pairs' rotation bound: 62 cm ATE, every other
    check passed).

    pairs [E x 2] (i < j), rotation_deg / translation_m [E] -> [B] int64 boundaries"""
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    lo, hi = pairs.min(axis=1), pairs.max(axis=1)
    short = (hi - lo <= max_span) & (hi > lo)
    agrees = short & (np.asarray(rotation_deg) <= max_deg) & (np.asarray(translation_m) <= max_m)

    def crossing(mask: np.ndarray) -> np.ndarray:
        """[N - 1] how many of the pairs in mask cross each boundary."""
        change = np.zeros(num_frames + 1, np.int64)
        np.add.at(change, lo[mask], 1)
        np.add.at(change, hi[mask], -1)
        return np.cumsum(change)[:num_frames - 1]

    crossed, agreeing = crossing(short), crossing(agrees)
    return np.flatnonzero((crossed > 0) & (agreeing == 0)).astype(np.int64)


def fill_unregistered(solution: Solution, timestamps: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """Every frame gets a pose: unregistered frames are interpolated in time between registered ones
    (held past the ends); with nothing registered, every frame sits at the identity (and is counted)."""
    n = len(timestamps)
    reg = solution.registered
    if reg.sum() == 0:
        return np.repeat(np.eye(4)[None], n, axis=0), ["interpolated"] * n
    kind = ["interpolated" if not r else "bridged" if b else "registered" for r, b in zip(reg, solution.bridged)]
    return interpolate_missing(solution.world_from_cam, timestamps, reg), kind
