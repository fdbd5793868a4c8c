"""Exact nearest neighbours, batched over shapes: KD-trees on the CPU, chunked matmul elsewhere.

Nearest-neighbour *assignments* are piecewise constant in the coordinates, so they carry no
gradient; every function here returns plain tensors (no autograd graph).
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

# Rows of the (chunk, M) distance matrix computed at once on an accelerator: ~64 MiB float32.
_CHUNK_ELEMENTS = 16 * 1024 * 1024
# Larger leaves than scipy's default (16): 2x faster when query points sit far inside a shell
# (a sphere template around its target), ~5% slower once the shapes are close.
_LEAF_SIZE = 64


def _use_kdtree(x: torch.Tensor) -> bool:
    return x.device.type == "cpu"


class PointIndex:
    """A fixed batch of reference clouds (B, M, 3) that is queried many times (the DDK targets).

    On the CPU it keeps one cKDTree per shape (built once); elsewhere it keeps the tensor and
    answers queries with chunked exact brute force.
    """

    def __init__(self, ref: torch.Tensor, workers: int = 1):
        self.ref = ref.detach()
        self.workers = workers
        self.trees = [cKDTree(r.double().cpu().numpy(), leafsize=_LEAF_SIZE) for r in self.ref] if _use_kdtree(ref) else None

    def query(self, x: torch.Tensor, k: int = 1, distances: bool = True) -> tuple[torch.Tensor | None, torch.Tensor]:
        """Nearest k reference points of each query point.

        Args:
            x: (B, N, 3) query points, same batch size and device as the reference.
            distances: False skips the squared distances (None is returned in their place):
                a DDK step needs only the assignments.
        Returns:
            d2 (B, N, k) squared distances (x's dtype) and idx (B, N, k) int64 into the reference.
        """
        if self.trees is None:
            return _brute_knn(x.detach(), self.ref, k, distances)
        xs = x.detach().double().cpu().numpy()
        idx = np.empty(xs.shape[:2] + (k,), dtype=np.int64)
        for b, tree in enumerate(self.trees):
            _, i = tree.query(xs[b], k=k, workers=self.workers)
            idx[b] = i.reshape(xs.shape[1], k)
        idx_t = torch.from_numpy(idx)
        return (_gather_d2(x.detach(), self.ref, idx_t) if distances else None), idx_t


def nearest(x: torch.Tensor, y: torch.Tensor, workers: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """For every point of x its nearest point in y.

    Args:
        x: (B, N, 3), y: (B, M, 3).
    Returns:
        d2 (B, N) squared distances and idx (B, N) int64 indices into y.
    """
    d2, idx = PointIndex(y, workers).query(x, 1)
    return d2[..., 0], idx[..., 0]


def knn_self(x: torch.Tensor, k: int, workers: int = 1) -> torch.Tensor:
    """Indices of the k nearest *other* points of every point of x: (B, N, k) int64."""
    if x.shape[1] <= k:
        raise ValueError(f"knn_self: need more than k={k} points, got {x.shape[1]}")
    _, idx = PointIndex(x, workers).query(x, k + 1, distances=False)
    return drop_self(idx)


def drop_self(idx: torch.Tensor) -> torch.Tensor:
    # The point itself is normally the first hit; with exact duplicates it may come later, so
    # remove it wherever it is and keep the k others in distance order.
    B, N, k1 = idx.shape
    own = torch.arange(N, device=idx.device).view(1, N, 1)
    if bool((idx[..., 0:1] == own).all()):  # the usual case, no duplicates: self is every row's first hit
        return idx[..., 1:]
    is_self = idx == own
    # If self is missing from the k+1 hits (k+1 duplicates), drop the last one instead.
    no_self = ~is_self.any(-1, keepdim=True)
    is_self = is_self | (no_self & (torch.arange(k1, device=idx.device) == k1 - 1))
    # Exactly one True per row: stable-sort it to the end, keep the first k.
    order = torch.argsort(is_self.to(torch.int8), dim=-1, stable=True)
    return torch.gather(idx, -1, order)[..., : k1 - 1]


def _gather_d2(x: torch.Tensor, ref: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    B, N, k = idx.shape
    idx = idx.to(ref.device)
    nn = torch.gather(ref, 1, idx.reshape(B, N * k, 1).expand(-1, -1, 3)).reshape(B, N, k, 3)
    return ((x.unsqueeze(2) - nn) ** 2).sum(-1)


def _brute_knn(x: torch.Tensor, y: torch.Tensor, k: int, distances: bool = True) -> tuple[torch.Tensor | None, torch.Tensor]:
    B, N, _ = x.shape
    M = y.shape[1]
    rows = max(1, _CHUNK_ELEMENTS // max(M, 1))
    out_i = []
    y2 = (y * y).sum(-1)  # (B, M)
    for start in range(0, N, rows):
        xc = x[:, start : start + rows]
        d2 = (xc * xc).sum(-1, keepdim=True) - 2 * xc @ y.transpose(1, 2) + y2.unsqueeze(1)
        out_i.append(torch.topk(d2, k, dim=-1, largest=False).indices)
    idx = torch.cat(out_i, 1)
    # Distances recomputed from the coordinates: exact, not the cancellation-prone expansion.
    return (_gather_d2(x, y, idx) if distances else None), idx
