"""SE(3) transformation synchronization: dense repeated squaring (ours), chaining, eigendecomposition.

Conventions used by every synchronizer in this package:

- a pairwise transform for pair (i, j) is `cam_i_from_cam_j` (maps points of view j into view i);
  pairs may be given in either order, the reverse direction uses the inverse transform;
- `confidence[p] >= 0` weighs pair p; zero-confidence pairs are not edges;
- the result is `world_from_cam` for every view, with view 0 as the world (pose 0 = identity).

Dense method (paper Sec. 3.4 and appendix, rewritten for column vectors): the block matrix A has
blocks A_ij = c_ij * cam_i_from_cam_j for i != j and A_jj = c_j * I (c_j = sum_k c_jk), and each
block column is divided by its confidence sum 2 c_j. With consistent inputs, A = P^-1 (C ⊗ I) P for
P = blockdiag(world_from_cam_j) and C a column-stochastic lazy random walk, so block (0, j) of
A^(2^t) tends to m_0j * cam_0_from_cam_j. (The paper multiplies row vectors and therefore reads the
first block *column*; for column vectors it is the first block *row*.) Each block is divided by its
mass m_0j (bottom-right element), expressed relative to block (0, 0) (so view 0 is exactly the
identity) and its rotation projected to SO(3); see `_poses_from_block_row` for why the anchoring
comes before the projection.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import torch

from .geometry import invert_transform, make_transform, polar_rotation, project_to_so3

logger = logging.getLogger("syncpose.syncmatch")


class SynchronizationError(ValueError):
    """The pose graph cannot be synchronized (disconnected, bad pairs, vanished masses)."""


@dataclass(frozen=True)
class SyncConfig:
    """Dense synchronization settings.

    num_squarings: fixed t (A is squared t times), or None to choose it from N and the edge set:
    the smallest t >= ceil(log2 N) for which every view's mass m_0j in the first block row is at
    least `min_mass_ratio` times its limit value (computed on the N x N confidence walk, cheap).
    A ratio of 0.5 means the walk has nearly mixed, which is also when the rotation part has
    converged to the least-squares fixed point; a fixed t that leaves masses below it is logged.
    """

    num_squarings: int | None = None
    min_mass_ratio: float = 0.5
    max_squarings: int = 64

    def __post_init__(self) -> None:
        if self.num_squarings is not None and self.num_squarings < 0:
            raise ValueError(f"SyncConfig.num_squarings must be >= 0, got {self.num_squarings}")
        if not 0.0 < self.min_mass_ratio < 1.0:
            raise ValueError(f"SyncConfig.min_mass_ratio must be in (0, 1), got {self.min_mass_ratio}")


@dataclass
class SyncResult:
    """world_from_cam: [N x 4 x 4] float64 (view 0 = identity); masses: [N] m_0j; num_squarings: t."""

    world_from_cam: torch.Tensor
    masses: torch.Tensor
    num_squarings: int


def canonical_edges(
    num_views: int, pairs: torch.Tensor, transforms: torch.Tensor, confidence: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Validate edges, orient them as i < j, drop zero-confidence ones, cast to float64.

    pairs: [P x 2], transforms: [P x 4 x 4] cam_i_from_cam_j, confidence: [P]
    -> (pairs [E x 2] with i < j, cam_i_from_cam_j [E x 4 x 4] float64, confidence [E] float64)
    """
    if pairs.ndim != 2 or pairs.shape[1] != 2:
        raise SynchronizationError(f"pairs must be [P x 2], got {tuple(pairs.shape)}")
    if transforms.shape != (pairs.shape[0], 4, 4) or confidence.shape != (pairs.shape[0],):
        raise SynchronizationError(
            f"need transforms [P x 4 x 4] and confidence [P] for P={pairs.shape[0]} pairs, got "
            f"{tuple(transforms.shape)} and {tuple(confidence.shape)}"
        )
    if num_views < 1:
        raise SynchronizationError(f"num_views must be >= 1, got {num_views}")
    pairs = pairs.long()
    if pairs.numel() and (pairs.min() < 0 or pairs.max() >= num_views):
        raise SynchronizationError(f"pair indices must lie in [0, {num_views}), got range "
                                   f"[{int(pairs.min())}, {int(pairs.max())}]")
    if bool((pairs[:, 0] == pairs[:, 1]).any()):
        raise SynchronizationError("pairs contain a self-pair (i, i)")
    conf = confidence.double()
    if bool((conf < 0).any()) or not bool(torch.isfinite(conf).all()):
        raise SynchronizationError("confidences must be finite and >= 0")
    trans = transforms.double()
    flip = pairs[:, 0] > pairs[:, 1]
    if bool(flip.any()):
        trans = torch.where(flip[:, None, None], invert_transform(trans), trans)
        pairs = torch.where(flip[:, None], pairs.flip(1), pairs)
    keep = conf > 0
    return pairs[keep], trans[keep], conf[keep]


def check_connected(num_views: int, pairs: torch.Tensor) -> None:
    """Raise SynchronizationError naming the views that no edge path links to view 0.

    pairs: [E x 2] edges with positive confidence
    """
    parent = list(range(num_views))

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for a, b in pairs.tolist():
        parent[find(a)] = find(b)
    root = find(0)
    lost = [v for v in range(num_views) if find(v) != root]
    if lost:
        shown = ", ".join(map(str, lost[:20])) + (" ..." if len(lost) > 20 else "")
        raise SynchronizationError(
            f"pose graph is disconnected: {len(lost)} of {num_views} views have no path of "
            f"positive-confidence pairs to view 0 (views {shown})"
        )


def confidence_walk(num_views: int, pairs: torch.Tensor, confidence: torch.Tensor) -> torch.Tensor:
    """Column-stochastic lazy walk: C[i, j] = c_ij / (2 c_j), C[j, j] = 1/2.

    pairs: [E x 2], confidence: [E] -> [N x N] float64
    """
    c = torch.zeros(num_views, num_views, dtype=torch.float64, device=confidence.device)
    c = c.index_put((pairs[:, 0], pairs[:, 1]), confidence, accumulate=True)
    c = c.index_put((pairs[:, 1], pairs[:, 0]), confidence, accumulate=True)
    degree = c.sum(0)
    c = c + torch.diag(degree)
    return c / (2.0 * degree).clamp_min(1e-300).unsqueeze(0)


def block_matrix(
    num_views: int, pairs: torch.Tensor, transforms: torch.Tensor, confidence: torch.Tensor
) -> torch.Tensor:
    """Column-normalised confidence-weighted block matrix A (see module docstring).

    pairs: [E x 2] (i < j), transforms: [E x 4 x 4] cam_i_from_cam_j float64, confidence: [E]
    -> A: [4N x 4N] float64
    """
    n = num_views
    blocks = torch.zeros(n, n, 4, 4, dtype=torch.float64, device=transforms.device)
    conf = confidence.double()
    blocks = blocks.index_put((pairs[:, 0], pairs[:, 1]), conf[:, None, None] * transforms, accumulate=True)
    blocks = blocks.index_put((pairs[:, 1], pairs[:, 0]), conf[:, None, None] * invert_transform(transforms), accumulate=True)
    degree = torch.zeros(n, dtype=torch.float64, device=transforms.device)
    degree = degree.index_add(0, pairs[:, 0], conf).index_add(0, pairs[:, 1], conf)
    eye = torch.eye(4, dtype=torch.float64, device=transforms.device)
    idx = torch.arange(n, device=transforms.device)
    blocks[idx, idx] = degree[:, None, None] * eye
    blocks = blocks / (2.0 * degree).clamp_min(1e-300)[None, :, None, None]
    return blocks.permute(0, 2, 1, 3).reshape(4 * n, 4 * n)


def choose_num_squarings(
    num_views: int, pairs: torch.Tensor, confidence: torch.Tensor, config: SyncConfig = SyncConfig()
) -> tuple[int, torch.Tensor]:
    """Number of squarings t so that no view's mass m_0j in A^(2^t) is tiny.

    The masses follow the N x N confidence walk C exactly (bottom rows of the blocks), whose
    limit is m_0j -> v_0 = c_0 / sum_k c_k; C is squared until min_j m_0j >= min_mass_ratio * v_0.

    -> (t, masses [N]) ; raises SynchronizationError if max_squarings is not enough
    """
    walk = confidence_walk(num_views, pairs, confidence)
    degree = torch.zeros(num_views, dtype=torch.float64, device=walk.device)
    degree = degree.index_add(0, pairs[:, 0], confidence.double()).index_add(0, pairs[:, 1], confidence.double())
    limit = degree[0] / degree.sum()
    t_min = max(0, math.ceil(math.log2(max(num_views, 1))))
    if config.num_squarings is not None:
        power = walk
        for _ in range(config.num_squarings):
            power = power @ power
        tiny = int((power[0] < config.min_mass_ratio * limit).sum())
        if tiny:
            logger.warning(
                "dense sync with a fixed %d squarings: %d of %d views stay below %.2g x their limit mass "
                "(smallest %.3g); their poses are unreliable (leave num_squarings=None to choose t from the graph)",
                config.num_squarings, tiny, num_views, config.min_mass_ratio, float(power[0].min()),
            )
        return config.num_squarings, power[0]
    power = walk
    for t in range(config.max_squarings + 1):
        if t >= t_min and float(power[0].min()) >= config.min_mass_ratio * float(limit):
            return t, power[0]
        power = power @ power
    raise SynchronizationError(
        f"masses did not spread to every view after {config.max_squarings} squarings "
        f"(min mass {float(power[0].min()):.3g}, limit {float(limit):.3g}); the graph is too weakly connected"
    )


def _poses_from_block_row(row: torch.Tensor, masses: torch.Tensor) -> torch.Tensor:
    """Normalise mass, express in view 0's frame, project to SE(3). row: [N x 4 x 4] -> [N x 4 x 4]

    With noisy rotations the rotation rows of A^k decay like lambda^k (lambda < 1, the top
    eigenvalue of the rotation part) while the masses do not, so block (0, j) is close to
    [lambda^k R_j, lambda^k t_j + d; 0, 1] with a common offset d. Anchoring with the affine
    inverse of block (0, 0) *before* projecting cancels both d and the lambda^k shrinkage of the
    translations (projecting first and anchoring after would shrink all translations by lambda^k).
    """
    blocks = row / masses[:, None, None]
    scale = float(torch.det(blocks[0, :3, :3]).detach().abs()) ** (1.0 / 3.0)
    if not scale > 1e-100:
        raise SynchronizationError(
            f"the rotation part of view 0's block vanished (scale {scale:.3g}); the pairwise rotations "
            "are too inconsistent for this many squarings (set SyncConfig.num_squarings lower)"
        )
    relative = torch.linalg.solve(blocks[:1], blocks)  # block(0,0)^-1 block(0,j)
    return make_transform(polar_rotation(relative[:, :3, :3]), relative[:, :3, 3])


def synchronize(
    num_views: int,
    pairs: torch.Tensor,
    transforms: torch.Tensor,
    confidence: torch.Tensor,
    config: SyncConfig = SyncConfig(),
) -> SyncResult:
    """Dense synchronization by repeated squaring of the block matrix (float64, differentiable).

    Cost O(N^3 t) with t ~ log2 of the walk's mixing time; use `synchronize_sparse` for long
    sequences.

    pairs: [P x 2] (long), transforms: [P x 4 x 4] cam_i_from_cam_j, confidence: [P] (>= 0)
    -> SyncResult (world_from_cam [N x 4 x 4] float64, view 0 = identity)
    """
    pairs, trans, conf = canonical_edges(num_views, pairs, transforms, confidence)
    if num_views == 1:
        eye = torch.eye(4, dtype=torch.float64, device=transforms.device).unsqueeze(0)
        return SyncResult(eye, torch.ones(1, dtype=torch.float64, device=transforms.device), 0)
    check_connected(num_views, pairs)
    t, masses = choose_num_squarings(num_views, pairs, conf.detach(), config)
    if float(masses.min()) <= 1e-300:
        raise SynchronizationError(f"with {t} squarings some views keep zero mass; increase num_squarings")
    power = block_matrix(num_views, pairs, trans, conf)
    for _ in range(t):
        power = power @ power
    row = power[:4].reshape(4, num_views, 4).permute(1, 0, 2)  # [N x 4 x 4] blocks (0, j)
    mass = row[:, 3, 3]
    logger.debug("dense sync: N=%d, %d edges, t=%d, min mass %.3g", num_views, len(pairs), t, float(mass.detach().min()))
    return SyncResult(_poses_from_block_row(row, mass), mass, t)


def synchronize_chain(num_views: int, pairs: torch.Tensor, transforms: torch.Tensor) -> torch.Tensor:
    """Naive baseline: compose adjacent transforms, world_from_cam_j = prod_{k<j} cam_k_from_cam_k+1.

    pairs: [P x 2] (must contain every (k, k+1)), transforms: [P x 4 x 4] cam_i_from_cam_j
    -> world_from_cam [N x 4 x 4] float64
    """
    ones = torch.ones(pairs.shape[0], dtype=torch.float64, device=transforms.device)
    pairs, trans, _ = canonical_edges(num_views, pairs, transforms, ones)
    lookup = {(a, b): k for k, (a, b) in enumerate(pairs.tolist())}
    poses = [torch.eye(4, dtype=torch.float64, device=transforms.device)]
    for k in range(num_views - 1):
        if (k, k + 1) not in lookup:
            raise SynchronizationError(f"chaining needs every adjacent pair; ({k}, {k + 1}) is missing")
        poses.append(poses[-1] @ trans[lookup[(k, k + 1)]])
    return torch.stack(poses)


def solve_translations_dense(
    num_views: int, pairs: torch.Tensor, transforms: torch.Tensor, confidence: torch.Tensor, rotations: torch.Tensor
) -> torch.Tensor:
    """Least-squares translations given rotations, view 0 anchored at 0 (dense solve, differentiable).

    Minimises sum_ij c_ij ||t_j - R_i t_ij - t_i||^2 over both directions of each edge.

    pairs: [E x 2] (i < j), transforms: [E x 4 x 4] cam_i_from_cam_j, confidence: [E],
    rotations: [N x 3 x 3] world_from_cam rotations -> translations [N x 3]
    """
    n = num_views
    a, b = pairs[:, 0], pairs[:, 1]
    lap = torch.zeros(n, n, dtype=torch.float64, device=transforms.device)
    lap = lap.index_put((a, b), -confidence, accumulate=True).index_put((b, a), -confidence, accumulate=True)
    lap = lap.index_put((a, a), confidence, accumulate=True).index_put((b, b), confidence, accumulate=True)
    t_ab = transforms[:, :3, 3]
    t_ba = invert_transform(transforms)[:, :3, 3]
    rhs = torch.zeros(n, 3, dtype=torch.float64, device=transforms.device)
    rhs = rhs.index_add(0, b, confidence[:, None] * (rotations[a] @ t_ab[..., None])[..., 0])
    rhs = rhs.index_add(0, a, confidence[:, None] * (rotations[b] @ t_ba[..., None])[..., 0])
    free = torch.linalg.solve(lap[1:, 1:], rhs[1:])
    return torch.cat([torch.zeros_like(free[:1]), free], dim=0)


def synchronize_eig(
    num_views: int, pairs: torch.Tensor, transforms: torch.Tensor, confidence: torch.Tensor
) -> torch.Tensor:
    """Baseline of Arrigoni et al. / Gojcic et al.: rotations from the top-3 eigenvectors, then LS translations.

    The symmetric matrix G has blocks c_ij R_ij (R_ij the rotation of cam_i_from_cam_j) and
    c_i I on the diagonal; with D = diag(c_i), the top-3 eigenvectors U of D^-1/2 G D^-1/2 give
    D^-1/2 U = [R_1^T; ...; R_N^T] O for an unknown orthogonal O, removed by anchoring view 0.
    Its gradient involves 1 / (lambda_i - lambda_j) over the (nearly) equal top eigenvalues.

    pairs: [P x 2], transforms: [P x 4 x 4] cam_i_from_cam_j, confidence: [P]
    -> world_from_cam [N x 4 x 4] float64 (view 0 = identity)
    """
    pairs, trans, conf = canonical_edges(num_views, pairs, transforms, confidence)
    check_connected(num_views, pairs)
    n = num_views
    blocks = torch.zeros(n, n, 3, 3, dtype=torch.float64, device=trans.device)
    rot = trans[:, :3, :3]
    blocks = blocks.index_put((pairs[:, 0], pairs[:, 1]), conf[:, None, None] * rot, accumulate=True)
    blocks = blocks.index_put((pairs[:, 1], pairs[:, 0]), conf[:, None, None] * rot.transpose(-1, -2), accumulate=True)
    degree = torch.zeros(n, dtype=torch.float64, device=trans.device)
    degree = degree.index_add(0, pairs[:, 0], conf).index_add(0, pairs[:, 1], conf)
    idx = torch.arange(n, device=trans.device)
    blocks[idx, idx] = degree[:, None, None] * torch.eye(3, dtype=torch.float64, device=trans.device)
    scale = degree.rsqrt()
    blocks = blocks * scale[:, None, None, None] * scale[None, :, None, None]
    sym = blocks.permute(0, 2, 1, 3).reshape(3 * n, 3 * n)
    _, vectors = torch.linalg.eigh(sym)
    top = vectors[:, -3:] * scale.repeat_interleave(3)[:, None]  # [3N x 3] ~ [R_i^T O]
    basis = top.reshape(n, 3, 3).transpose(-1, -2)  # O^T R_i
    if float(torch.det(basis[0].detach())) < 0:
        basis = torch.cat([basis[:, :2], -basis[:, 2:]], dim=1)
    rotations = project_to_so3(basis)
    rotations = rotations[:1].transpose(-1, -2) @ rotations
    translations = solve_translations_dense(n, pairs, trans, conf, rotations)
    return make_transform(rotations, translations)
