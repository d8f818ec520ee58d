"""Linear-time synchronization for long sequences (beyond the paper).

The dense power iteration converges to poses X_j with X = X A, i.e. for every view j

    c_j X_j = sum_i c_ij X_i cam_i_from_cam_j        (c_j = sum_i c_ij).

These equations are the normal equations of the weighted least-squares objective
sum_ij c_ij ||X_j - X_i T_ij||^2 of the appendix. Anchoring view 0 (X_0 = I) and solving them
directly, without iterating, gives two symmetric positive-definite systems:

- rotations (unconstrained 3x3, Y_j = R_j^T): c_j Y_j - sum_i c_ij R_ji Y_i = 0, a block
  "connection Laplacian" with 3x3 blocks;
- translations, given the projected rotations: c_j t_j - sum_i c_ij t_i = sum_i c_ij R_i t_ij,
  a scalar graph Laplacian with three right-hand sides.

With edges only between views less than w apart both matrices are block-banded (bandwidth w),
so a block-banded Cholesky solves them in O(N w^2) time and O(N w) memory. The rotations are
then projected to SO(3). On a consistent input this is exact, like the dense squaring. On noisy
inputs the rotations agree with the converged dense ones (both solve the same fixed-point
equations), while the translations differ slightly: the dense limit is an eigenvector of the
whole block matrix, whose rotation eigenvalue lambda < 1 couples into the translation equations
as (lambda I - C) instead of the Laplacian (I - C). On small graphs the difference is far below
the noise level; on long, weakly connected video graphs the walk's slow modes make it visible and
this plain least-squares solution is the more accurate one (see benchmarks/sync_benchmark.py).
"""

from __future__ import annotations

import logging

import torch

from .geometry import invert_transform, make_transform, project_to_so3
from .synchronization import SynchronizationError, canonical_edges, check_connected

logger = logging.getLogger("syncpose.syncmatch")


def block_banded_cholesky(band: torch.Tensor) -> torch.Tensor:
    """Cholesky factor of a symmetric positive-definite block-banded matrix.

    band[r, k] holds block (r, r - k) of the lower triangle (k = 0 is the diagonal; entries with
    r - k < 0 are ignored). The factor is returned in the same layout.

    band: [n x (w+1) x b x b] -> [n x (w+1) x b x b]
    """
    n, width, b, _ = band.shape
    w = width - 1
    # Padding to 2w+1 offsets lets the row update read L[r, r-k] for k up to 2w as zeros.
    factor = torch.zeros(n, 2 * w + 1, b, b, dtype=band.dtype, device=band.device)
    offsets = torch.arange(1, w + 1, device=band.device)
    infos = []
    for j in range(n):
        prev = factor[j, 1 : w + 1]  # L[j, j-q], q = 1..w
        diag = band[j, 0] - torch.einsum("qab,qcb->ac", prev, prev)
        chol, info = torch.linalg.cholesky_ex(diag)  # no host sync per step; checked once below
        infos.append(info)
        factor[j, 0] = chol
        count = min(w, n - 1 - j)
        if count == 0:
            continue
        m = offsets[:count]
        rows = j + m
        # L[j+m, j-q] for q = 1..w sits at offset m + q of row j+m.
        cross = factor[rows[:, None], (m[:, None] + offsets[None, :])]  # [count x w x b x b]
        update = band[rows, m] - torch.einsum("mqab,qcb->mac", cross, prev)
        # L[j+m, j] = update @ chol^-T  <=>  chol @ L^T = update^T
        sol = torch.linalg.solve_triangular(chol.expand(count, b, b), update.transpose(-1, -2), upper=False)
        factor[rows, m] = sol.transpose(-1, -2)
    failed = (torch.stack(infos) != 0).nonzero()
    if failed.numel():
        raise SynchronizationError(
            f"synchronization system is not positive definite (first failure at block row {int(failed[0, 0])})"
        )
    return factor[:, : w + 1].contiguous()


def block_banded_solve(factor: torch.Tensor, rhs: torch.Tensor) -> torch.Tensor:
    """Solve (L L^T) x = rhs with L from `block_banded_cholesky`.

    factor: [n x (w+1) x b x b], rhs: [n x b x c] -> x: [n x b x c]
    """
    n, width, b, _ = factor.shape
    w = width - 1
    z = torch.zeros_like(rhs)
    for j in range(n):
        acc = rhs[j]
        k = min(w, j)
        if k:
            acc = acc - torch.einsum("kab,kbc->ac", factor[j, 1 : k + 1], z[j - k : j].flip(0))
        z[j] = torch.linalg.solve_triangular(factor[j, 0], acc, upper=False)
    x = torch.zeros_like(rhs)
    for j in range(n - 1, -1, -1):
        acc = z[j]
        k = min(w, n - 1 - j)
        if k:
            ks = torch.arange(1, k + 1, device=factor.device)
            below = factor[j + ks, ks]  # L[j+k, j]
            acc = acc - torch.einsum("kba,kbc->ac", below, x[j + 1 : j + 1 + k])
        x[j] = torch.linalg.solve_triangular(factor[j, 0].transpose(-1, -2), acc, upper=True)
    return x


def _assemble(
    num_free: int, width: int, block: int, dtype: torch.dtype, device: torch.device
) -> torch.Tensor:
    return torch.zeros(num_free, width + 1, block, block, dtype=dtype, device=device)


@torch.no_grad()
def synchronize_sparse(
    num_views: int, pairs: torch.Tensor, transforms: torch.Tensor, confidence: torch.Tensor
) -> torch.Tensor:
    """Linear-time synchronization over windowed edges (see module docstring). Not differentiable.

    pairs: [P x 2] (long), transforms: [P x 4 x 4] cam_i_from_cam_j, confidence: [P] (>= 0)
    -> world_from_cam [N x 4 x 4] float64 (view 0 = identity)
    """
    pairs, trans, conf = canonical_edges(num_views, pairs, transforms, confidence)
    device = trans.device
    if num_views == 1:
        return torch.eye(4, dtype=torch.float64, device=device).unsqueeze(0)
    check_connected(num_views, pairs)
    a, b = pairs[:, 0], pairs[:, 1]
    width = int((b - a).max())
    free = num_views - 1  # unknowns are views 1..N-1 at rows 0..N-2
    rot_ab = trans[:, :3, :3]
    eye3 = torch.eye(3, dtype=torch.float64, device=device)

    # Rotations: block (j, j) = c_j I, block (b, a) = -c R_ab^T (lower triangle, a < b).
    rot_band = _assemble(free, width, 3, torch.float64, device)
    degree = torch.zeros(num_views, dtype=torch.float64, device=device)
    degree = degree.index_add(0, a, conf).index_add(0, b, conf)
    rot_band[:, 0] = degree[1:, None, None] * eye3
    inner = a > 0
    rot_band.index_put_(
        (b[inner] - 1, (b - a)[inner]), -conf[inner, None, None] * rot_ab[inner].transpose(-1, -2), accumulate=True
    )
    rot_rhs = torch.zeros(free, 3, 3, dtype=torch.float64, device=device)
    anchor = a == 0
    rot_rhs = rot_rhs.index_add(0, b[anchor] - 1, conf[anchor, None, None] * rot_ab[anchor].transpose(-1, -2))
    y = block_banded_solve(block_banded_cholesky(rot_band), rot_rhs)  # Y_j = R_j^T
    rotations = torch.cat([eye3[None], project_to_so3(y.transpose(-1, -2))], dim=0)

    # Translations: scalar Laplacian, three right-hand sides.
    lap_band = _assemble(free, width, 1, torch.float64, device)
    lap_band[:, 0, 0, 0] = degree[1:]
    zero = torch.zeros_like(b[inner])
    lap_band.index_put_((b[inner] - 1, (b - a)[inner], zero, zero), -conf[inner], accumulate=True)
    t_ab = trans[:, :3, 3]
    t_ba = invert_transform(trans)[:, :3, 3]
    rhs = torch.zeros(num_views, 3, dtype=torch.float64, device=device)
    rhs = rhs.index_add(0, b, conf[:, None] * (rotations[a] @ t_ab[..., None])[..., 0])
    rhs = rhs.index_add(0, a, conf[:, None] * (rotations[b] @ t_ba[..., None])[..., 0])
    t = block_banded_solve(block_banded_cholesky(lap_band), rhs[1:, None, :])[:, 0]
    translations = torch.cat([torch.zeros(1, 3, dtype=torch.float64, device=device), t], dim=0)
    logger.debug("sparse sync: N=%d, %d edges, window %d", num_views, len(pairs), width)
    return make_transform(rotations, translations)
