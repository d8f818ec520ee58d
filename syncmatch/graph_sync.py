"""Synchronization over arbitrary sparse pair graphs (window edges plus long loop closures).

`synchronize_graph` solves the same anchored normal equations as `synchronize_sparse` (see
sparse_sync.py): a 3x3-block rotation connection Laplacian, projection to SO(3), then a scalar
Laplacian for the translations. Instead of a block-banded Cholesky it assembles scipy.sparse
matrices in one vectorised shot and factorises them with SuperLU under a minimum-degree ordering
of A^T + A (symmetric mode, diagonal pivots), so long edges cost fill-in only where the graph
really has cycles, not a bandwidth of N. On video graphs (window 5 plus a few hundred random long
edges) this is near-linear in N; see benchmarks/graph_sync_benchmark.py for the measurement
against conjugate gradients.

`robust_synchronize` wraps it in an iteratively re-weighted loop that drops grossly inconsistent
edges. Three observations shape it:

- a wrong edge in the first linear solve can pull its views far off (the relaxation shrinks a
  frustrated view's block), so that its neighbours' edges look worse than it does. The loop
  therefore starts from the short edges that close triangles or 4-cycles of the measurements
  themselves, and checks every other edge against that solution first;
- a wrong edge that closes a long loop barely shows in its own residual, least squares bends the
  loop towards it. Its *deleted* residual r / (1 - h) (the edge against all other edges, leverage
  h = w R_eff) does show it. Leverages come from the scalar Laplacian (exactly the translation
  system; the rotation system is its rotated copy on consistent data): a seeded random
  projection for all edges, exact solves where the leverage is high;
- when one view is pulled off, all its edges disagree with the rest; the one to blame is the edge
  whose prediction of the view disagrees with the predictions of the view's other neighbours.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
import scipy.sparse.linalg as spla
from scipy.spatial.transform import Rotation
import torch

from .geometry import invert_transform, make_transform, project_to_so3, relative_transforms, rotation_error_deg
from .synchronization import SynchronizationError, canonical_edges, check_connected

logger = logging.getLogger("syncpose.syncmatch")

# Minimum-degree ordering on A^T + A with diagonal pivoting: a sparse Cholesky in all but name.
_SPLU_OPTIONS = {"permc_spec": "MMD_AT_PLUS_A", "diag_pivot_thresh": 0.0, "options": {"SymmetricMode": True}}


def _factorize(matrix: sp.spmatrix, what: str) -> spla.SuperLU:
    try:
        return spla.splu(sp.csc_matrix(matrix), **_SPLU_OPTIONS)
    except RuntimeError as error:  # SuperLU reports "Factor is exactly singular"
        raise SynchronizationError(f"the {what} system of the pose graph is singular ({error})") from error


def _scalar_laplacian(num_views: int, a: np.ndarray, b: np.ndarray, conf: np.ndarray) -> sp.csc_matrix:
    """Weighted graph Laplacian with view 0 removed (grounded). -> [(N-1) x (N-1)]"""
    degree = np.bincount(a, conf, num_views) + np.bincount(b, conf, num_views)
    inner = a > 0
    ai, bi, ci = a[inner] - 1, b[inner] - 1, conf[inner]
    free = np.arange(num_views - 1)
    rows = np.concatenate([free, ai, bi])
    cols = np.concatenate([free, bi, ai])
    vals = np.concatenate([degree[1:], -ci, -ci])
    return sp.csc_matrix((vals, (rows, cols)), shape=(num_views - 1, num_views - 1))


def _rotation_system(
    num_views: int, a: np.ndarray, b: np.ndarray, conf: np.ndarray, rot_ab: np.ndarray
) -> tuple[sp.csc_matrix, np.ndarray]:
    """Anchored connection Laplacian for Y_j = R_j^T (unknown views 1..N-1).

    Block (j, j) = c_j I, block (a, b) = -c R_ab, block (b, a) = -c R_ab^T; edges to view 0 move
    to the right-hand side as c R_0b^T. -> (matrix [3(N-1) x 3(N-1)], rhs [3(N-1) x 3])
    """
    free = num_views - 1
    degree = np.bincount(a, conf, num_views) + np.bincount(b, conf, num_views)
    k = np.arange(3)
    diag = (3 * np.arange(free)[:, None] + k[None, :]).ravel()
    inner = a > 0
    ai, bi, ci, ri = a[inner] - 1, b[inner] - 1, conf[inner], rot_ab[inner]
    # Entry (r, s) of block (a, b) sits at (3a + r, 3b + s); the same value is entry (s, r) of
    # block (b, a), at (3b + s, 3a + r).
    row_a = np.broadcast_to(3 * ai[:, None, None] + k[None, :, None], ri.shape).ravel()
    col_b = np.broadcast_to(3 * bi[:, None, None] + k[None, None, :], ri.shape).ravel()
    upper = (-ci[:, None, None] * ri).ravel()
    rows = np.concatenate([diag, row_a, col_b])
    cols = np.concatenate([diag, col_b, row_a])
    vals = np.concatenate([np.repeat(degree[1:], 3), upper, upper])
    matrix = sp.csc_matrix((vals, (rows, cols)), shape=(3 * free, 3 * free))
    anchor = a == 0
    rhs = np.zeros((free, 3, 3))
    np.add.at(rhs, b[anchor] - 1, conf[anchor, None, None] * rot_ab[anchor].transpose(0, 2, 1))
    return matrix, rhs.reshape(3 * free, 3)


@torch.no_grad()
def synchronize_graph(
    num_views: int,
    pairs: torch.Tensor,
    transforms: torch.Tensor,
    confidence: torch.Tensor,
    *,
    symmetric_translations: bool = False,
) -> torch.Tensor:
    """Least-squares synchronization over any sparse connected pair graph. Not differentiable.

    Same normal equations as `synchronize_sparse` (which needs a small bandwidth), solved with
    sparse LU factorisations (SuperLU, minimum-degree ordering) on the CPU; the result is
    returned on the device of `transforms`. Duplicate pairs add up.

    Translations: by default the fixed-point equations of the dense method (and of
    `synchronize_sparse`), c_j t_j - sum_i c_ij t_i = sum_i c_ij R_i t_ij, where each edge
    predicts t_b - t_a from a's rotation in one row and t_a - t_b from b's in the other. On
    inconsistent rotations these two predictions disagree and their sum acts as a net force
    that travels through the graph (across a bridge too). `symmetric_translations=True` uses
    both rows of an edge for the average of the two predictions instead: the exact normal
    equations of sum_e c_e ||t_b - t_a - d_e||^2, which leaves components joined by a single
    edge independent.

    pairs: [E x 2] (long), transforms: [E x 4 x 4] cam_i_from_cam_j, confidence: [E] (>= 0)
    -> world_from_cam [N x 4 x 4] float64 (view 0 = identity)
    """
    pairs, trans, conf = canonical_edges(num_views, pairs, transforms, confidence)
    device = trans.device
    if num_views == 1:
        return torch.eye(4, dtype=torch.float64, device=device).unsqueeze(0)
    a, b = (x.cpu().numpy() for x in pairs.unbind(1))
    if _components_np(num_views, a, b).max() > 0:
        check_connected(num_views, pairs)  # raises, naming the views
    c = conf.cpu().numpy()
    t_np = trans.cpu().numpy()
    rot_ab = t_np[:, :3, :3]

    matrix, rhs = _rotation_system(num_views, a, b, c, rot_ab)
    y = _factorize(matrix, "rotation").solve(rhs).reshape(num_views - 1, 3, 3)  # Y_j = R_j^T
    eye3 = torch.eye(3, dtype=torch.float64)
    rotations = torch.cat([eye3[None], project_to_so3(torch.from_numpy(y).transpose(-1, -2))], dim=0)

    rot_np = rotations.numpy()
    t_ab = t_np[:, :3, 3]
    t_ba = invert_transform(trans.cpu())[:, :3, 3].numpy()
    from_a = np.einsum("eij,ej->ei", rot_np[a], t_ab)  # t_b - t_a seen from a
    from_b = np.einsum("eij,ej->ei", rot_np[b], t_ba)  # t_a - t_b seen from b
    if symmetric_translations:
        from_a = 0.5 * (from_a - from_b)
        from_b = -from_a
    rhs_t = np.zeros((num_views, 3))
    np.add.at(rhs_t, b, c[:, None] * from_a)
    np.add.at(rhs_t, a, c[:, None] * from_b)
    lap = _scalar_laplacian(num_views, a, b, c)
    t = _factorize(lap, "translation").solve(rhs_t[1:])
    translations = torch.from_numpy(np.concatenate([np.zeros((1, 3)), t], axis=0))
    result = make_transform(rotations, translations)
    if not bool(torch.isfinite(result).all()):
        raise SynchronizationError("graph synchronization produced non-finite poses (ill-conditioned graph)")
    logger.debug("graph sync: N=%d, %d edges", num_views, len(a))
    return result.to(device)


def _components_np(num_views: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Component label per view, labels numbered in the order of their first view. -> [N]"""
    graph = sp.coo_matrix((np.ones(len(a)), (a, b)), shape=(num_views, num_views))
    _, labels = csgraph.connected_components(graph, directed=False)
    _, first = np.unique(labels, return_index=True)  # first view of each raw label
    rank = np.empty(len(first), dtype=np.int64)
    rank[np.argsort(first)] = np.arange(len(first))
    return rank[labels]


def connected_components(num_views: int, pairs: torch.Tensor) -> torch.Tensor:
    """Connected components of the pair graph (every given pair is an edge).

    pairs: [E x 2] -> labels [N] long, 0..C-1 numbered in the order of each component's first view
    (a view without edges is a component of its own)
    """
    if pairs.ndim != 2 or pairs.shape[1] != 2:
        raise SynchronizationError(f"pairs must be [E x 2], got {tuple(pairs.shape)}")
    p = pairs.long().cpu().numpy()
    if p.size and (p.min() < 0 or p.max() >= num_views):
        raise SynchronizationError(f"pair indices must lie in [0, {num_views})")
    return torch.from_numpy(_components_np(num_views, p[:, 0], p[:, 1])).to(pairs.device)


def pair_residuals(
    world_from_cam: torch.Tensor, pairs: torch.Tensor, transforms: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """How far each measured cam_i_from_cam_j is from the poses' relative transform.

    The translation residual is the distance between the measured and the predicted position of
    camera j in camera i's frame.

    world_from_cam: [N x 4 x 4], pairs: [E x 2], transforms: [E x 4 x 4] cam_i_from_cam_j
    -> (rotation residual [E] degrees, translation residual [E] metres), float64
    """
    predicted = relative_transforms(world_from_cam.double(), pairs.long())
    measured = transforms.to(predicted.device, torch.float64)
    rot = rotation_error_deg(measured[:, :3, :3], predicted[:, :3, :3])
    trans = (measured[:, :3, 3] - predicted[:, :3, 3]).norm(dim=-1)
    return rot, trans


def component_bridges(
    num_views: int, pairs: torch.Tensor, confidence: torch.Tensor
) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """Components of the positive-confidence graph and the bridges that join them into a tree.

    Only components with at least two views take part (views without a positive-confidence edge
    are left for the caller to interpolate). Components are joined along a minimum spanning tree
    of their gaps in time (frame index), each bridge between the two nearest frames; for
    components that do not interleave in time this joins consecutive components.

    pairs: [E x 2], confidence: [E] -> (labels [N] int64 (see `connected_components`), bridges
    [(i, j), ...] with i < j, sorted)
    """
    conf_np = confidence.detach().double().cpu().numpy()
    p = pairs.long().cpu().numpy()
    active = conf_np > 0
    labels = _components_np(num_views, p[active, 0], p[active, 1])
    size = np.bincount(labels)
    frames = np.flatnonzero(size[labels] >= 2)  # sorted in time
    lab = labels[frames]
    step = np.flatnonzero(lab[1:] != lab[:-1])  # consecutive frames in different components
    bridges: list[tuple[int, int]] = []
    if step.size:
        u, v = lab[step], lab[step + 1]
        gap = (frames[step + 1] - frames[step]).astype(np.float64)
        lo, hi = np.minimum(u, v), np.maximum(u, v)
        order = np.lexsort((gap, hi, lo))  # per component pair, the smallest gap first
        first = np.ones(len(order), dtype=bool)
        first[1:] = (lo[order][1:] != lo[order][:-1]) | (hi[order][1:] != hi[order][:-1])
        best = order[first]
        count = int(labels.max()) + 1
        graph = sp.coo_matrix((gap[best], (lo[best], hi[best])), shape=(count, count)).tocsr()
        tree = csgraph.minimum_spanning_tree(graph).tocoo()
        chosen = {(int(x), int(y)) for x, y in zip(tree.row, tree.col)}
        for k in best:
            if (int(lo[k]), int(hi[k])) in chosen:
                bridges.append((int(frames[step[k]]), int(frames[step[k] + 1])))
        bridges.sort()
    return labels, bridges


def bridge_components(
    num_views: int,
    pairs: torch.Tensor,
    transforms: torch.Tensor,
    confidence: torch.Tensor,
    weak: float = 1e-3,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, list[tuple[int, int]]]:
    """Join the components of a disconnected graph with weak identity edges (for one joint solve).

    The bridges are those of `component_bridges`. A bridge is the identity transform with
    confidence `weak` times the smallest positive confidence. In exact least squares a single edge
    between two components changes neither one's internal geometry. But in `synchronize_graph`
    the rotation relaxation anchors a component only softly through a weak bridge, and the default
    one-sided translation equations pass the far component's net imbalance through the bridge,
    divided by the bridge's tiny weight: on inconsistent real registrations that carried a
    component ~100 m away. Poses for export should come from `place_components` instead (each
    component solved on its own, then placed rigidly); this joint form stays for callers that need
    one connected graph.

    pairs: [E x 2], transforms: [E x 4 x 4], confidence: [E]
    -> (pairs [E+B x 2], transforms [E+B x 4 x 4], confidence [E+B], bridges [(i, j), ...] with i < j)
    """
    if not weak > 0:
        raise ValueError(f"bridge_components: weak must be > 0, got {weak}")
    canonical_edges(num_views, pairs, transforms, confidence)  # validates shapes, indices, confidences
    _, bridges = component_bridges(num_views, pairs, confidence)
    if not bridges:
        return pairs, transforms, confidence, []
    conf_np = confidence.detach().double().cpu().numpy()
    weight = weak * float(conf_np[conf_np > 0].min())
    new_pairs = torch.tensor(bridges, dtype=pairs.dtype, device=pairs.device)
    eye = torch.eye(4, dtype=transforms.dtype, device=transforms.device).expand(len(bridges), 4, 4)
    new_conf = torch.full((len(bridges),), weight, dtype=confidence.dtype, device=confidence.device)
    logger.info("bridged %d pose-graph components with %d weak edges", len(bridges) + 1, len(bridges))
    return (torch.cat([pairs, new_pairs]), torch.cat([transforms, eye]), torch.cat([confidence, new_conf]), bridges)


BRIDGE_STEPS = ("identity", "constant_velocity")


def _velocity(poses: np.ndarray, labels: np.ndarray, frames: np.ndarray, view: int, direction: int
              ) -> tuple[np.ndarray, int] | None:
    """The registered step that arrives at `view` moving in `direction` (+1: forward in time):
    cam_prev_from_cam_view for the nearest earlier (direction -1: later) view of the same
    component, as (step [4 x 4], frames it spans), or None if the component has no such view."""
    same = np.flatnonzero(labels == labels[view])
    before = same[same < view] if direction > 0 else same[same > view]
    if not len(before):
        return None
    prev = int(before.max() if direction > 0 else before.min())
    return np.linalg.inv(poses[prev]) @ poses[view], max(1, int(abs(frames[view] - frames[prev])))


def _step_power(step: np.ndarray, span: int, frames: int) -> np.ndarray:
    """A rigid step over `span` frames, continued for `frames` frames at its per-frame rate.

    The per-frame step is (R^(1/span), t / span) (exactly the step for span 1); it is composed
    `frames` times. -> [4 x 4]
    """
    if frames <= 0:
        return np.eye(4)
    per_frame = np.eye(4)
    rotvec = Rotation.from_matrix(step[:3, :3]).as_rotvec()
    per_frame[:3, :3] = Rotation.from_rotvec(rotvec / span).as_matrix()
    per_frame[:3, 3] = step[:3, 3] / span
    return np.linalg.matrix_power(per_frame, frames)


def place_components(
    world_from_cam: torch.Tensor,
    labels: torch.Tensor | np.ndarray,
    bridges: list[tuple[int, int]],
    anchor: int,
    step: str = "constant_velocity",
    max_velocity_frames: int = 10,
    frames: np.ndarray | None = None,
) -> torch.Tensor:
    """Place separately solved components rigidly next to each other across their bridges.

    Each component's poses are right as a rigid whole but sit in a frame of their own. Starting
    from the component of view `anchor` (left as it is), every component reached through a bridge
    (i, j) is moved by one rigid transform so that its bridge frame starts where its registered
    neighbour on the other side is: the same pose (`identity`), or that neighbour continued at its
    own last registered step per frame across the gap (`constant_velocity`, for at most
    `max_velocity_frames` frames; identity when the neighbour's component has no step to
    continue). No weight is involved: a bridge cannot carry a component anywhere, and the step
    across a gap is never larger than a registered step (times the gap up to
    `max_velocity_frames`).

    world_from_cam: [N x 4 x 4] (each component in its own frame; views outside every component
    are returned unchanged), labels: [N] component per view, bridges: [(i, j), ...] joining the
    components into a tree (see `component_bridges`), anchor: a view, frames: [N] increasing frame
    number of each view, for the lengths of steps and gaps (None: the view indices; pass it when the
    views are a subset of the frames, e.g. frames without pairs left out)
    -> world_from_cam [N x 4 x 4] float64, on the device of the input
    """
    if step not in BRIDGE_STEPS:
        raise ValueError(f"place_components: step must be one of {BRIDGE_STEPS}, got {step!r}")
    lab = np.asarray(labels.cpu().numpy() if isinstance(labels, torch.Tensor) else labels, dtype=np.int64)
    poses = world_from_cam.detach().double().cpu().numpy().copy()
    if lab.shape != (len(poses),):
        raise ValueError(f"place_components: labels must be [{len(poses)}], got {lab.shape}")
    frame_no = np.arange(len(poses)) if frames is None else np.asarray(frames, dtype=np.int64)
    if frame_no.shape != (len(poses),) or np.any(np.diff(frame_no) <= 0):
        raise ValueError(f"place_components: frames must be [{len(poses)}] and increasing")
    placed = {int(lab[anchor])}
    pending = list(bridges)
    while pending:
        progress = False
        for bridge in list(pending):
            i, j = bridge
            li, lj = int(lab[i]), int(lab[j])
            if (li in placed) == (lj in placed):
                if li in placed:  # both sides already placed: a cycle of bridges, nothing to do
                    pending.remove(bridge)
                continue
            near, far = (i, j) if li in placed else (j, i)
            direction = 1 if far > near else -1
            across = np.eye(4)  # cam_near_from_cam_far across the gap
            if step == "constant_velocity":
                found = _velocity(poses, lab, frame_no, near, direction)
                if found is not None:
                    gap = int(abs(frame_no[far] - frame_no[near]))
                    across = _step_power(found[0], found[1], min(gap, max_velocity_frames))
            move = poses[near] @ across @ np.linalg.inv(poses[far])  # new_world_from_old_world of far's component
            members = lab == lab[far]
            poses[members] = move[None] @ poses[members]
            placed.add(int(lab[far]))
            pending.remove(bridge)
            progress = True
        if not progress:
            raise ValueError(f"place_components: bridges {pending} do not reach the anchor's component")
    return torch.from_numpy(poses).to(world_from_cam.device)


@dataclass(frozen=True)
class RobustSyncConfig:
    """Robust synchronization settings.

    A normalised residual z compares an edge with all *other* edges: its deleted residual
    r / (1 - h) divided by sqrt(s^2 / c + d^2 R_rest), where c is its confidence over the median
    confidence, R_rest the effective resistance between its views through the rest of the graph
    (how far the rest drifts between them), d^2 the drift per unit of resistance (the noise level
    sigma the graph itself shows, a robust median over edges; for translations plus the rotation
    drift over the stretch's lever arm) and s = max(scale, sigma). z is the larger of the rotation
    and the translation value. Edges are weighted by confidence / (1 + (p / cauchy_width)^2) with
    p = min(z, local inconsistency at the view), the same p that orders the drops.
    """

    rotation_scale_deg: float = 2.0
    translation_scale_m: float = 0.05
    max_iterations: int = 10
    # An edge whose normalised residual exceeds this is dropped (while the graph stays connected).
    drop_factor: float = 4.0
    readmit_factor: float = 2.0  # a dropped edge whose normalised residual falls below this is used again
    worst_fraction: float = 0.5  # per iteration, drop only edges with z >= worst_fraction * max z ...
    cauchy_width: float = 2.0
    leverage_probes: int = 64  # random projections for the effective resistances
    exact_leverage_above: float = 0.5  # ... and solve exactly where the estimated leverage exceeds this
    max_exact_leverages: int = 4096
    seed: int = 0  # of the random projections
    # Edges spanning at most this many frames are "short" (None: the largest span that at least
    # half of the views have an edge of, i.e. the window). Short cycles are only checked on short
    # edges: several wrong loop closures between the same two places agree with each other, so
    # their cycles prove nothing; long edges are always checked against the short-edge solution.
    short_span: int | None = None

    def __post_init__(self) -> None:
        if self.rotation_scale_deg <= 0 or self.translation_scale_m <= 0:
            raise ValueError(f"RobustSyncConfig: scales must be > 0, got {self}")
        if not 0 < self.readmit_factor <= self.drop_factor:
            raise ValueError(f"RobustSyncConfig: need 0 < readmit_factor <= drop_factor, got {self}")
        if self.max_iterations < 0 or self.leverage_probes < 1 or not 0 < self.worst_fraction <= 1:
            raise ValueError(f"RobustSyncConfig: bad iteration / probe / fraction settings in {self}")


@dataclass
class RobustSyncResult:
    """world_from_cam: [N x 4 x 4]; per input edge [E]: weights (final confidence used, 0 = dropped
    or zero input confidence), dropped (bool), residuals against the final poses and the
    normalised residual z of the last round (against the poses before the final solve);
    iterations: re-weighting rounds run."""

    world_from_cam: torch.Tensor
    weights: torch.Tensor
    dropped: torch.Tensor
    rotation_residual_deg: torch.Tensor
    translation_residual_m: torch.Tensor
    iterations: int
    normalized_residual: torch.Tensor | None = None


def _grounded_solver(num_views: int, a: np.ndarray, b: np.ndarray, w: np.ndarray) -> spla.SuperLU:
    return _factorize(_scalar_laplacian(num_views, a, b, w), "leverage")


def _solve_grounded(lu: spla.SuperLU, rhs: np.ndarray) -> np.ndarray:
    """rhs: [N x k] (row 0 = view 0, ignored) -> x [N x k] with x_0 = 0"""
    return np.concatenate([np.zeros((1, rhs.shape[1])), lu.solve(np.ascontiguousarray(rhs[1:]))], axis=0)


def _exact_resistance(lu: spla.SuperLU, num_views: int, qa: np.ndarray, qb: np.ndarray, chunk: int = 256) -> np.ndarray:
    out = np.empty(len(qa))
    for s in range(0, len(qa), chunk):
        i, j = qa[s:s + chunk], qb[s:s + chunk]
        cols = np.arange(len(i))
        rhs = np.zeros((num_views, len(i)))
        rhs[i, cols] += 1.0
        rhs[j, cols] -= 1.0
        x = _solve_grounded(lu, rhs)
        out[s:s + chunk] = x[i, cols] - x[j, cols]
    return out


def _effective_resistance(
    num_views: int, a: np.ndarray, b: np.ndarray, w: np.ndarray, qa: np.ndarray, qb: np.ndarray,
    qw: np.ndarray, config: RobustSyncConfig,
) -> np.ndarray:
    """Effective resistance between views qa and qb in the graph (a, b, w).

    Random projection (R(i,j) = ||W^1/2 B L^-1 (e_i - e_j)||^2 sketched with `leverage_probes` sign
    vectors), replaced by an exact solve where the estimated leverage qw * R is high.
    -> [Q]
    """
    lu = _grounded_solver(num_views, a, b, w)
    rng = np.random.default_rng(config.seed)
    k = config.leverage_probes
    signs = rng.choice(np.array([-1.0, 1.0]), size=(len(a), k)) * (np.sqrt(w)[:, None] / math.sqrt(k))
    rhs = np.zeros((num_views, k))
    np.add.at(rhs, a, signs)
    np.add.at(rhs, b, -signs)
    z = _solve_grounded(lu, rhs)
    resistance = ((z[qa] - z[qb]) ** 2).sum(1)
    high = np.flatnonzero(qw * resistance > config.exact_leverage_above)
    if len(high) > config.max_exact_leverages:
        logger.debug("robust sync: %d high-leverage edges, exact resistance for the %d highest only",
                     len(high), config.max_exact_leverages)
        high = high[np.argsort(-(qw * resistance)[high])[: config.max_exact_leverages]]
    if len(high):
        resistance[high] = _exact_resistance(lu, num_views, qa[high], qb[high])
    return np.maximum(resistance, 0.0)


def _normalized_residuals(
    num_views: int, a: np.ndarray, b: np.ndarray, conf: np.ndarray, weights: np.ndarray,
    in_use: np.ndarray, residuals: tuple[np.ndarray, np.ndarray], lever: np.ndarray, config: RobustSyncConfig,
) -> np.ndarray:
    """Normalised residual z per edge (see RobustSyncConfig); 0 for edges nothing can check.

    The translation drift through the rest of the graph also carries its rotation drift over a
    lever arm (`lever` [E], see _lever_arms). -> [E]"""
    scale = float(np.median(conf[conf > 0]))
    c_in = conf / scale
    w = weights / scale
    considered = conf > 0
    resistance = np.zeros(len(a))
    resistance[considered] = _effective_resistance(
        num_views, a[in_use], b[in_use], w[in_use], a[considered], b[considered],
        np.where(in_use, w, 0.0)[considered], config,
    )
    h = np.where(in_use, w * resistance, 0.0)
    free = 1.0 - h
    checkable = considered & (free > 1e-6)  # (nearly) bridges fit exactly: nothing to compare with
    free = np.where(checkable, free, 1.0)
    rest = resistance / free  # resistance through the other edges
    z = np.zeros(len(a))
    sample = checkable & (h < 0.95)  # held-back edges too: a chain has no other redundancy
    inv_c = 1.0 / np.maximum(c_in, 1e-12)
    drift_rot = 0.0
    for residual, unit in zip(residuals, (config.rotation_scale_deg, config.translation_scale_m)):
        deleted = residual / free
        spread = deleted / np.sqrt(inv_c + rest)
        sigma = float(np.median(spread[sample])) if sample.sum() >= 5 else unit
        floor = max(unit, sigma)
        drift = sigma**2 + drift_rot  # per unit of resistance
        zz = deleted / np.sqrt(floor**2 * inv_c + drift * rest)
        z = np.maximum(z, np.where(checkable, zz, 0.0))
        drift_rot = (math.radians(sigma) * lever) ** 2  # for the translations, next
    return z


def _lever_arms(a: np.ndarray, b: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Per edge (a, b), the RMS distance of the cameras a..b (in time) from the two ends: the lever
    arm over which rotation drift along that stretch moves the predicted position. -> [E]"""
    first = np.concatenate([np.zeros((1, 3)), np.cumsum(centres, axis=0)])
    second = np.concatenate([[0.0], np.cumsum((centres**2).sum(1))])
    count = (b - a + 1).astype(np.float64)
    total, squares = first[b + 1] - first[a], second[b + 1] - second[a]
    out = np.zeros(len(a))
    for end in (a, b):
        c = centres[end]
        out += (squares - 2.0 * (c * total).sum(1) + count * (c**2).sum(1)) / count
    return np.sqrt(np.maximum(out / 2.0, 0.0))


def _local_inconsistency(
    num_views: int, a: np.ndarray, b: np.ndarray, poses: np.ndarray, transforms: np.ndarray,
    in_use: np.ndarray, focus: np.ndarray, config: RobustSyncConfig,
) -> np.ndarray:
    """How far each edge's prediction of a view is from what the view's other neighbours predict.

    Edge (a, b) predicts view b's pose as X_a T_ab and view a's as X_b T_ab^-1; neither uses the
    solved pose of the predicted view, so a view pulled off by one wrong edge still gets a
    consistent majority from its other neighbours. Per view (with >= 3 predictions) the medoid is
    the prediction with the smallest median distance to the others; an edge's value is its
    distance to the medoid at the *better* of its two ends, distances being
    max(angle / rotation_scale, shift / translation_scale). A wrong edge is the odd one out at
    both ends; a right edge next to a view pulled off is odd only at the far end (its prediction
    there starts from the pulled-off pose). Views with fewer predictions say nothing, and only
    the views of `focus` edges are examined (inf elsewhere).

    poses: [N x 4 x 4] world_from_cam, transforms: [E x 4 x 4] cam_a_from_cam_b, in_use/focus: [E]
    -> [E]
    """
    out = np.full(len(a), np.inf)
    views = np.zeros(num_views, dtype=bool)
    views[a[focus]] = views[b[focus]] = True
    edges = np.flatnonzero(in_use & (views[a] | views[b]))
    if not len(edges):
        return out
    pred = np.concatenate([poses[a[edges]] @ transforms[edges], poses[b[edges]] @ _rigid_inverse(transforms[edges])])
    vertex = np.concatenate([b[edges], a[edges]])
    owner = np.concatenate([edges, edges])
    keep = views[vertex]
    order = np.flatnonzero(keep)[np.argsort(vertex[keep], kind="stable")]
    rot = pred[order, :3, :3].reshape(-1, 9)
    pos = pred[order, :3, 3]
    vertex, owner = vertex[order], owner[order]
    degree = np.bincount(vertex, minlength=num_views)
    start = np.concatenate([[0], np.cumsum(degree)[:-1]])

    def distance(i: np.ndarray, j: np.ndarray) -> np.ndarray:
        cos = ((rot[i] * rot[j]).sum(1) - 1.0) / 2.0
        angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
        shift = np.linalg.norm(pos[i] - pos[j], axis=1)
        return np.maximum(angle / config.rotation_scale_deg, shift / config.translation_scale_m)

    count = degree[vertex]  # predictions at each entry's view
    informative = count >= 3
    if not informative.any():
        return out
    first = np.repeat(np.arange(len(vertex)), count)
    block = np.repeat(np.cumsum(count) - count, count)
    second = start[vertex][first] + (np.arange(len(first)) - block)
    other = first != second
    first, second = first[other], second[other]
    dist = distance(first, second)
    srt = np.lexsort((dist, first))
    offset = np.concatenate([[0], np.cumsum(count - 1)[:-1]])
    median = np.full(len(vertex), np.inf)  # lower median of the distances to the others
    median[informative] = dist[srt][(offset + (count - 2) // 2)[informative]]
    by_view = np.lexsort((median, vertex))  # per view, the entry with the smallest median first
    sorted_view = vertex[by_view]
    head = np.ones(len(by_view), dtype=bool)
    head[1:] = sorted_view[1:] != sorted_view[:-1]
    medoid = np.full(num_views, -1)
    medoid[sorted_view[head]] = by_view[head]
    local = np.full(len(vertex), np.inf)
    local[informative] = distance(np.flatnonzero(informative), medoid[vertex[informative]])
    np.minimum.at(out, owner, local)
    return out


def _rigid_inverse(t: np.ndarray) -> np.ndarray:
    out = np.zeros_like(t)
    rot_t = t[:, :3, :3].transpose(0, 2, 1)
    out[:, :3, :3] = rot_t
    out[:, :3, 3] = -np.einsum("kab,kb->ka", rot_t, t[:, :3, 3])
    out[:, 3, 3] = 1.0
    return out


def _cycle_error(product: np.ndarray, length: int, config: RobustSyncConfig) -> np.ndarray:
    """How far cycle products are from the identity, in scales (noise grows ~ sqrt(length)). -> [C]"""
    cos = (np.trace(product[:, :3, :3], axis1=1, axis2=2) - 1.0) / 2.0
    angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    shift = np.linalg.norm(product[:, :3, 3], axis=1)
    root = math.sqrt(length)
    return np.maximum(angle / (config.rotation_scale_deg * root), shift / (config.translation_scale_m * root))


def _cycle_screen(
    num_views: int, a: np.ndarray, b: np.ndarray, transforms: np.ndarray, considered: np.ndarray,
    config: RobustSyncConfig, chunk: int = 200_000,
) -> np.ndarray:
    """Check the measurements themselves on the triangles and 4-cycles through each edge.

    No solution is involved, so a wrong edge cannot hide by pulling its views. 4-cycles are only
    searched for edges without a closing triangle.

    -> status [E] int8: 1 supported (a short cycle through it closes within drop_factor scales),
       -1 contradicted (it lies on short cycles, none of which closes), 0 unknown (no short cycle)
    """
    n = num_views
    edges = np.flatnonzero(considered)
    src = np.concatenate([a[edges], b[edges]])
    dst = np.concatenate([b[edges], a[edges]])
    mats = np.concatenate([transforms[edges], _rigid_inverse(transforms[edges])])  # cam_src_from_cam_dst
    order = np.lexsort((dst, src))
    src, dst, mats = src[order], dst[order], mats[order]
    indptr = np.concatenate([[0], np.cumsum(np.bincount(src, minlength=n))])
    keys, first = np.unique(src * n + dst, return_index=True)

    def lookup(u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        key = u * n + v
        pos = np.minimum(np.searchsorted(keys, key), len(keys) - 1)
        return keys[pos] == key, first[pos]

    def expand(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """All directed entries out of each query vertex. -> (query index [M], entry [M])"""
        count = indptr[vertices + 1] - indptr[vertices]
        query = np.repeat(np.arange(len(vertices)), count)
        entry = np.repeat(indptr[vertices] - (np.cumsum(count) - count), count) + np.arange(int(count.sum()))
        return query, entry

    best = np.full(len(a), np.inf)
    seen = np.zeros(len(a), dtype=bool)
    # Triangles a -> b -> c -> a.
    q, e1 = expand(b[edges])
    c = dst[e1]
    found, back = lookup(c, a[edges][q])
    keep = (c != a[edges][q]) & found
    q, e1, back = q[keep], e1[keep], back[keep]
    if len(q):
        product = transforms[edges][q] @ mats[e1] @ mats[back]
        np.minimum.at(best, edges[q], _cycle_error(product, 3, config))
        seen[edges[q]] = True
    # 4-cycles a -> b -> d -> c -> a, in chunks of edges.
    # Cycles close within drop_factor scales, or within drop_factor times the typical closure
    # where the data are noisier than the scales say.
    level = max(1.0, float(np.median(best[seen]))) if seen.any() else None
    rest = edges[~(best[edges] < config.drop_factor * (level or 1.0))]
    fan = (indptr[b[rest] + 1] - indptr[b[rest]]).astype(np.float64) * max(1.0, float(np.diff(indptr).mean()))
    bounds = np.searchsorted(np.cumsum(fan), np.arange(chunk, fan.sum() + chunk, chunk))
    lo = 0
    for hi in np.unique(np.concatenate([bounds + 1, [len(rest)]])):
        part = rest[lo:hi]
        lo = hi
        if not len(part):
            continue
        q, e1 = expand(b[part])
        d = dst[e1]
        keep = d != a[part][q]
        q, e1 = q[keep], e1[keep]
        r, e2 = expand(dst[e1])
        q = q[r]
        e1 = e1[r]
        c = dst[e2]
        start, end = a[part][q], b[part][q]
        found, back = lookup(c, start)
        keep = (c != start) & (c != end) & found
        q, e1, e2, back = q[keep], e1[keep], e2[keep], back[keep]
        if not len(q):
            continue
        product = transforms[part][q] @ mats[e1] @ mats[e2] @ mats[back]
        np.minimum.at(best, part[q], _cycle_error(product, 4, config))
        seen[part[q]] = True
    if level is None:
        level = max(1.0, float(np.median(best[seen]))) if seen.any() else 1.0
    status = np.zeros(len(a), dtype=np.int8)
    status[seen] = np.where(best[seen] < config.drop_factor * level, 1, -1)
    return status


def _initial_edges(
    num_views: int, a: np.ndarray, b: np.ndarray, conf: np.ndarray, status: np.ndarray
) -> np.ndarray:
    """Supported edges, joined into one graph by the fewest other edges (a spanning tree of the
    supported components: unknown before contradicted edges, short spans in time first, then
    higher confidence). -> [E] bool"""
    considered = conf > 0
    base = considered & (status == 1)
    labels = _components_np(num_views, a[base], b[base])
    count = int(labels.max()) + 1
    if count == 1:
        return base
    others = np.flatnonzero(considered & ~base)
    u, v = labels[a[others]], labels[b[others]]
    cross = u != v
    others, u, v = others[cross], u[cross], v[cross]
    rank = np.empty(len(others))
    rank[np.lexsort((-conf[others], b[others] - a[others], status[others] != 0))] = np.arange(len(others))
    lo, hi = np.minimum(u, v), np.maximum(u, v)
    order = np.lexsort((rank, hi, lo))
    head = np.ones(len(order), dtype=bool)
    head[1:] = (lo[order][1:] != lo[order][:-1]) | (hi[order][1:] != hi[order][:-1])
    best = order[head]
    graph = sp.coo_matrix((rank[best] + 1.0, (lo[best], hi[best])), shape=(count, count)).tocsr()
    tree = csgraph.minimum_spanning_tree(graph).tocoo()
    chosen = {(int(x), int(y)) for x, y in zip(tree.row, tree.col)}
    initial = base.copy()
    for k in best:
        if (int(lo[k]), int(hi[k])) in chosen:
            initial[others[k]] = True
    return initial


def _still_connected(num_views: int, a: np.ndarray, b: np.ndarray, keep: np.ndarray) -> bool:
    graph = sp.coo_matrix((np.ones(int(keep.sum())), (a[keep], b[keep])), shape=(num_views, num_views))
    return csgraph.connected_components(graph, directed=False)[0] == 1


def _worst_edges(
    num_views: int, a: np.ndarray, b: np.ndarray, kept: np.ndarray, candidates: np.ndarray,
    priority: np.ndarray, config: RobustSyncConfig,
) -> np.ndarray:
    """Candidates to drop this round: highest priority first, those within worst_fraction of the
    highest, at most one per view, none that would disconnect the `kept` graph. -> [E] bool"""
    out = np.zeros(len(a), dtype=bool)
    if not len(candidates):
        return out
    limit = config.worst_fraction * float(priority[candidates].max())
    candidates = candidates[np.argsort(-priority[candidates], kind="stable")]
    keep = kept.copy()
    touched: set[int] = set()
    for e in candidates[priority[candidates] >= limit]:
        if int(a[e]) in touched or int(b[e]) in touched:
            continue
        keep[e] = False
        if _still_connected(num_views, a, b, keep):
            out[e] = True
            touched.update((int(a[e]), int(b[e])))
        else:
            keep[e] = True
    return out


@torch.no_grad()
def robust_synchronize(
    num_views: int,
    pairs: torch.Tensor,
    transforms: torch.Tensor,
    confidence: torch.Tensor,
    config: RobustSyncConfig = RobustSyncConfig(),
    verified: torch.Tensor | None = None,
) -> RobustSyncResult:
    """`synchronize_graph` with iterative re-weighting and dropping of inconsistent edges.

    Views are frames in time order. First the measurements are screened on the triangles and
    4-cycles of the short edges (see RobustSyncConfig.short_span): the first solve uses the
    edges a closing cycle supports, joined into one graph by a spanning tree of the others
    (short spans first, then confidence); the rest are held back. Each round then computes every
    edge's normalised residual z against the others (see RobustSyncConfig), admits held-back
    edges with z < drop_factor on their first check (readmit_factor for edges that cycles
    contradicted, and for edges dropped later), drops the worst inconsistent edges in use
    (z > drop_factor, ordered by p = min(z, local inconsistency), p >= worst_fraction * max p, at
    most one per view per round, never one whose removal disconnects the graph: those stay,
    down-weighted), re-weights and solves again. It stops when a round leaves the dropped set
    unchanged, or after max_iterations rounds (max_iterations = 0: a plain synchronize_graph).
    Edges between two views with fewer than two other paths are hard to judge: at the ends of
    a window-3 chain a view has two edges, and which of two disagreeing ones is wrong is a guess.

    `verified` marks edges that other evidence confirms (e.g. the two depth maps agree under the
    edge's transform): without a closing short cycle they count as supported and enter the first
    solve. Without it a long sequence's loop closures are all checked against the short edges'
    solution alone, whose drift over thousands of frames can reject the right ones.

    pairs: [E x 2], transforms: [E x 4 x 4] cam_i_from_cam_j, confidence: [E] (>= 0), verified:
    [E] bool or None
    -> RobustSyncResult (world_from_cam [N x 4 x 4] float64, view 0 = identity; per-edge [E] outputs)
    """
    device = transforms.device
    conf_t = confidence.detach().double()
    if conf_t.shape != (pairs.shape[0],) or not bool(torch.isfinite(conf_t).all()) or bool((conf_t < 0).any()):
        raise SynchronizationError("confidence must be [E], finite and >= 0")
    if verified is not None and tuple(verified.shape) != (pairs.shape[0],):
        raise SynchronizationError(f"verified must be [E] = [{pairs.shape[0]}], got {tuple(verified.shape)}")
    # Validate and orient once; edge order is kept (nothing is filtered with unit confidences).
    pairs_c, trans_c, _ = canonical_edges(num_views, pairs, transforms, torch.ones_like(conf_t))
    a, b = (x.cpu().numpy() for x in pairs_c.unbind(1))
    trans_np = trans_c.cpu().numpy()
    conf = conf_t.cpu().numpy()
    considered = conf > 0
    weights = conf.copy()
    dropped = np.zeros(len(conf), dtype=bool)

    def solve(w: np.ndarray) -> torch.Tensor:
        return synchronize_graph(num_views, pairs_c, trans_c, torch.from_numpy(w).to(device))

    def stats(poses: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        rot, trans = pair_residuals(poses, pairs_c, trans_c)
        return rot.cpu().numpy(), trans.cpu().numpy()

    status = np.zeros(len(conf), dtype=np.int8)
    if num_views >= 3 and config.max_iterations > 0:
        check_connected(num_views, pairs_c[torch.from_numpy(considered)])
        # Start from the edges that short cycles confirm; the rest must prove themselves
        # against that solution (a wrong loop closure in the first solve can bend it badly).
        span = b - a
        short_span = config.short_span
        if short_span is None:
            counts = np.bincount(span[considered], minlength=2)
            short_span = int(np.flatnonzero(counts >= 0.5 * num_views).max(initial=1))
        status = _cycle_screen(num_views, a, b, trans_np, considered & (span <= short_span), config)
        if verified is not None:  # independent evidence counts as a closing cycle
            status[verified.detach().cpu().numpy().astype(bool) & considered & (status == 0)] = 1
        dropped = considered & ~_initial_edges(num_views, a, b, conf, status)
        weights = np.where(dropped, 0.0, conf)
        logger.debug("robust sync: %d edges supported by short cycles, %d contradicted, %d unknown; %d held back",
                     int((status == 1).sum()), int((status == -1).sum()), int(((status == 0) & considered).sum()),
                     int(dropped.sum()))
    poses = solve(weights)
    z = np.zeros(len(conf))
    iterations = 0
    for iterations in range(1, config.max_iterations + 1):
        if num_views < 3:
            iterations = 0
            break
        in_use = considered & ~dropped
        lever = _lever_arms(a, b, poses[:, :3, 3].cpu().numpy())
        z = _normalized_residuals(num_views, a, b, conf, weights, in_use, stats(poses), lever, config)
        # Only where it can matter: weights and drop order of edges with a large z.
        local = _local_inconsistency(num_views, a, b, poses.cpu().numpy(), trans_np, in_use,
                                     in_use & (z > config.readmit_factor), config)
        # z says whether an edge disagrees with the rest; local says which edge at a view is the
        # odd one out (a view pulled off by one wrong edge makes all its edges look wrong).
        priority = np.minimum(z, local)
        # Held-back edges no cycle spoke against get the drop threshold on their first check.
        admit = np.where((iterations == 1) & (status == 0), config.drop_factor, config.readmit_factor)
        new_dropped = dropped & ~(z < admit)
        new_dropped |= _worst_edges(num_views, a, b, considered & ~new_dropped,
                                    np.flatnonzero(in_use & (z > config.drop_factor)), priority, config)
        changed = not np.array_equal(new_dropped, dropped)
        dropped = new_dropped
        weights = np.where(considered & ~dropped, conf / (1.0 + (priority / config.cauchy_width) ** 2), 0.0)
        poses = solve(weights)
        logger.debug("robust sync round %d: %d dropped, max z %.3g",
                     iterations, int(dropped.sum()), float(z.max(initial=0)))
        if not changed:
            break
    rot, trans = stats(poses)
    if dropped.any():
        logger.info("robust sync: dropped %d of %d edges as inconsistent (%d rounds)",
                    int(dropped.sum()), int(considered.sum()), iterations)

    def back(x: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(x).to(device)

    return RobustSyncResult(poses, back(weights), back(dropped), back(rot), back(trans), iterations, back(z))
