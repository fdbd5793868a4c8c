"""PointNet++ primitives (Qi et al., 2017), batched in torch: farthest-point sampling, ball
query, gathering by index and inverse-distance interpolation from the three nearest points.

Shape letters: B batch, N points, M centroids, K neighbours per centroid, C channels.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["index_points", "farthest_point_sample", "ball_query", "three_nn_interpolate"]

# Exact distances: the matmul shortcut of cdist has ~1e-3 float32 error, enough to move points
# across a ball-query radius and to make a centroid's distance to itself non-zero.
_EXACT_CDIST = "donot_use_mm_for_euclid_dist"


# --------------------------------------------------------------------------------------------
# Point operations
# --------------------------------------------------------------------------------------------


def index_points(points: Tensor, idx: Tensor) -> Tensor:
    """Gather per-batch rows: points (B, N, C), idx (B, *S) long -> (B, *S, C)."""
    batch = torch.arange(points.shape[0], device=points.device)
    batch = batch.view(-1, *([1] * (idx.dim() - 1)))
    return points[batch, idx]


@torch.no_grad()
def farthest_point_sample(xyz: Tensor, m: int, generator: torch.Generator | None = None) -> Tensor:
    """Batched farthest point sampling.

    xyz (B, N, 3) -> indices (B, m) long. Starts at index 0 (deterministic) unless a generator
    is given, in which case the start index of each batch element is drawn from it.
    """
    b, n, _ = xyz.shape
    if not 1 <= m <= n:
        raise ValueError(f"farthest_point_sample: need 1 <= m <= N, got m={m}, N={n}")
    device = xyz.device
    if generator is None:
        farthest = torch.zeros(b, dtype=torch.long, device=device)
    else:
        farthest = torch.randint(n, (b,), generator=generator, device=generator.device).to(device)
    idx = torch.empty(b, m, dtype=torch.long, device=device)
    min_dist = torch.full((b, n), float("inf"), dtype=xyz.dtype, device=device)
    # (B, 3, N) layout: the per-step reduction over 3 coordinates runs along a leading axis,
    # several times faster on CPU than summing the last axis of (B, N, 3).
    xyz_t = xyz.transpose(1, 2).contiguous()
    for i in range(m):
        idx[:, i] = farthest
        centre = xyz_t.gather(2, farthest.view(b, 1, 1).expand(b, 3, 1))  # (B, 3, 1)
        min_dist = torch.minimum(min_dist, (xyz_t - centre).square().sum(1))
        farthest = min_dist.argmax(-1)
    return idx


@torch.no_grad()
def ball_query(radius: float, k: int, xyz: Tensor, centers: Tensor) -> Tensor:
    """Neighbours of each centre within `radius`.

    xyz (B, N, 3), centers (B, M, 3) -> indices (B, M, k) long. Returns the (up to) k nearest
    points within the radius, nearest first; missing slots repeat the first (nearest) one. A
    centre with no point within the radius gets its nearest point in every slot.
    """
    dist = torch.cdist(centers, xyz, compute_mode=_EXACT_CDIST)  # (B, M, N)
    kk = min(k, xyz.shape[1])
    # The k nearest points within the radius are the k nearest overall minus those outside it.
    vals, idx = dist.topk(kk, dim=-1, largest=False)  # ascending distance
    nearest = idx[..., :1]
    idx = torch.where(vals > radius, nearest, idx)
    if kk < k:
        idx = torch.cat([idx, nearest.expand(*nearest.shape[:-1], k - kk)], dim=-1)
    return idx


def _smallest_k(dist: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """k smallest entries of the last axis, ascending; overwrites `dist`. (*, M) -> 2 x (*, k).

    For very small k, k rounds of min are about twice as fast as topk on CPU.
    """
    vals, idx = [], []
    for _ in range(k):
        v, i = dist.min(-1, keepdim=True)
        vals.append(v)
        idx.append(i)
        dist.scatter_(-1, i, float("inf"))
    return torch.cat(vals, -1), torch.cat(idx, -1)


def three_nn_interpolate(xyz_dense: Tensor, xyz_sparse: Tensor, feats_sparse: Tensor) -> Tensor:
    """Inverse-squared-distance interpolation from the 3 nearest sparse points.

    xyz_dense (B, N, 3), xyz_sparse (B, M, 3), feats_sparse (B, M, C) -> (B, N, C).
    """
    with torch.no_grad():
        dist = torch.cdist(xyz_dense, xyz_sparse, compute_mode=_EXACT_CDIST)  # (B, N, M)
        d, idx = _smallest_k(dist, min(3, xyz_sparse.shape[1]))
        w = 1.0 / (d * d + 1e-8)
        w = w / w.sum(-1, keepdim=True)
    return (index_points(feats_sparse, idx) * w.unsqueeze(-1)).sum(-2)
