"""As-rigid-as-possible (ARAP) regularisation against the template, for the face kernel.

Why: a chamfer-driven deformation matches the target surface but cannot see motion along it, so
vertices slide (measured on the shared faces: mean per-vertex error ~1x the true displacement).
Keeping every one-ring as rigid as the template's lets the parts of the surface whose change the
chamfer does see (a jaw's edge, a lip corner) drag their rigid neighbourhood along.

ARAP energy (Sorkine & Alexa 2007), over directed neighbour pairs (p, k), template vertices t::

    E_arap(x, R) = sum_p sum_{k in N(p)} |(x_p - x_k) - R_p (t_p - t_k)|^2

with R_p the best rotation of p's one-ring (the "local step", closed form by SVD).  With R fixed,
``grad_x E_arap = 4 (L x - b)``, L the uniform graph Laplacian (degree minus adjacency) and
``b_p = sum_k (R_p + R_k)(t_p - t_k) / 2``.

The face kernel minimises a quadratic model ``sum_p w_p |x_p - q_p|^2 + (lam / 4) E_arap``
(q, w: the chamfer's targets and weights, see :func:`chamfer_anchors`), whose minimiser solves
the sparse system ``(W + lam L) x = W q + lam b``.  Solved matrix-free by Jacobi-preconditioned
conjugate gradients, batched, on any device.

Letters: B shapes, V vertices, M target points.  Units: the data's normalised coordinates.
"""

from __future__ import annotations

import warnings

import torch

from . import energies as E
from .energies import _scatter_rows, gather_points
from .topology import MeshTopology

# The screened-Laplacian CG's limits, shared with the compiled solve (arap_cpu): the two paths stop alike.
CG_ITERATIONS = 200
CG_RTOL = 1e-5


def adjacency_matrix(topo: MeshTopology, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """The (V, V) 0/1 adjacency as a sparse CSR tensor (on topo's device).

    A sparse matmul is ~40x faster on CPU than the equivalent gather + index_add.
    """
    p, k = topo.pairs[:, 0], topo.pairs[:, 1]
    V = topo.n_vertices
    values = torch.ones(len(p), dtype=dtype, device=p.device)
    with warnings.catch_warnings():  # "sparse CSR support is in beta": matmul is all we use
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_coo_tensor(torch.stack([p, k]), values, (V, V)).coalesce().to_sparse_csr()


def _neighbour_sum(adjacency: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """sum_{k in N(p)} x_k for x (B, V, C), through the CSR adjacency (V, V)."""
    B, V, C = x.shape
    flat = x.permute(1, 0, 2).reshape(V, B * C)
    return (adjacency @ flat).reshape(V, B, C).permute(1, 0, 2)


def laplacian_apply(x: torch.Tensor, topo: MeshTopology) -> torch.Tensor:
    """L x with L = D - A the uniform graph Laplacian: deg_p x_p - sum_{k in N(p)} x_k. (B, V, C)."""
    p, k = topo.pairs[:, 0], topo.pairs[:, 1]
    neighbour_sum = E.add_rows(x[:, k], p, x.shape[1])
    return topo.degree.to(x.dtype).view(1, -1, 1) * x - neighbour_sum


def one_ring_rotations(x: torch.Tensor, template: torch.Tensor, topo: MeshTopology,
                       adjacency: torch.Tensor | None = None) -> torch.Tensor:
    """R_p = argmin over rotations of sum_k |(x_p - x_k) - R (t_p - t_k)|^2. x (B, V, 3) -> (B, V, 3, 3).

    template: the reference shape t, (V, 3) for every shape or (B, V, 3) one per shape."""
    adjacency = adjacency_matrix(topo, x.dtype) if adjacency is None else adjacency
    B, V, _ = x.shape
    t = template.expand(B, -1, -1) if template.dim() == 3 else template.unsqueeze(0).expand(B, -1, -1)
    # Covariance S_p = sum_k (t_p - t_k)(x_p - x_k)^T, expanded into neighbour sums (sparse matmuls).
    outer = lambda a, b: a.unsqueeze(-1) * b.unsqueeze(-2)  # noqa: E731
    sum_x, sum_t = _neighbour_sum(adjacency, x), _neighbour_sum(adjacency, t)
    sum_tx = _neighbour_sum(adjacency, outer(t, x).reshape(B, V, 9)).reshape(B, V, 3, 3)
    deg = topo.degree.to(x.dtype).view(1, -1, 1, 1)
    cov = deg * outer(t, x) - outer(t, sum_x) - outer(sum_t, x) + sum_tx
    # R = V U^T from S = U S V^T, with a reflection fixed.
    u, _, vh = torch.linalg.svd(cov)
    r = vh.transpose(-1, -2) @ u.transpose(-1, -2)
    flip = torch.linalg.det(r) < 0
    if flip.any():
        u = u.clone()
        u[..., :, 2] = torch.where(flip.unsqueeze(-1), -u[..., :, 2], u[..., :, 2])
        r = vh.transpose(-1, -2) @ u.transpose(-1, -2)
    return r


def arap_energy(x: torch.Tensor, template: torch.Tensor, topo: MeshTopology, rotations: torch.Tensor) -> torch.Tensor:
    """E_arap(x, R) per shape: x (B, V, 3), rotations (B, V, 3, 3) -> (B,)."""
    p, k = topo.pairs[:, 0], topo.pairs[:, 1]
    e_t = template[p] - template[k]
    rotated = (rotations[:, p] @ e_t.unsqueeze(-1)).squeeze(-1)
    return (((x[:, p] - x[:, k]) - rotated) ** 2).sum((-1, -2))


def arap_rhs(template: torch.Tensor, topo: MeshTopology, rotations: torch.Tensor,
             adjacency: torch.Tensor | None = None) -> torch.Tensor:
    """b_p = sum_{k in N(p)} (R_p + R_k)(t_p - t_k) / 2, so that grad_x E_arap = 4 (L x - b). (B, V, 3).

    template: the reference shape t, (V, 3) for every shape or (B, V, 3) one per shape."""
    adjacency = adjacency_matrix(topo, rotations.dtype) if adjacency is None else adjacency
    B, V = rotations.shape[:2]
    t = template.expand(B, -1, -1) if template.dim() == 3 else template.unsqueeze(0).expand(B, -1, -1)
    deg = topo.degree.to(t.dtype).view(1, -1, 1)
    apply = lambda r, v: (r @ v.unsqueeze(-1)).squeeze(-1)  # noqa: E731
    # sum_k R_p (t_p - t_k) = R_p L t;  sum_k R_k (t_p - t_k) = deg_p... expanded as neighbour sums.
    lap_t = deg * t - _neighbour_sum(adjacency, t)
    r_t = apply(rotations, t)  # R_k t_k, summed over neighbours below
    sum_r = _neighbour_sum(adjacency, rotations.reshape(B, V, 9)).reshape(B, V, 3, 3)
    return 0.5 * (apply(rotations, lap_t) + apply(sum_r, t) - _neighbour_sum(adjacency, r_t))


def chamfer_anchors(x: torch.Tensor, points: torch.Tensor, normals: torch.Tensor | None, idx_xy: torch.Tensor,
                    idx_yx: torch.Tensor, point_to_plane: float, reverse_weight: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The chamfer as per-vertex quadratic anchors: sum_p w_p |x_p - q_p|^2 (up to a constant).

    Forward part: each vertex is pulled toward its nearest target point y(p), by the fraction
    ``point_to_plane`` along the target normal only (no tangential pull: no sliding) and the rest
    point-to-point.  Reverse part: every target point y whose nearest vertex is p pulls p toward
    y with weight ``reverse_weight`` (this is what reaches parts of the target the template does
    not cover yet).

    Args: x (B, V, 3); points (B, M, 3); normals (B, M, 3) unit or None (then point-to-point);
        idx_xy (B, V) nearest target of every vertex; idx_yx (B, M) nearest vertex of every target.
    Returns: q (B, V, 3) anchor positions, w (B, V) weights (>= 1).
    """
    nearest = gather_points(points, idx_xy)
    d = x - nearest
    if normals is not None and point_to_plane > 0:
        n = gather_points(normals, idx_xy)
        pull = point_to_plane * (d * n).sum(-1, keepdim=True) * n + (1.0 - point_to_plane) * d
    else:
        pull = d
    forward_anchor = x - pull
    count = _scatter_rows(torch.ones_like(points[..., :1]), idx_yx, x.shape[1])[..., 0]  # (B, V)
    pulled_to = _scatter_rows(points, idx_yx, x.shape[1])  # sum of the target points per vertex
    w = 1.0 + reverse_weight * count
    q = (forward_anchor + reverse_weight * pulled_to) / w.unsqueeze(-1)
    return q, w


def solve_screened_laplacian(w: torch.Tensor, lam: float, rhs: torch.Tensor, topo: MeshTopology, x0: torch.Tensor,
                             adjacency: torch.Tensor | None = None, iters: int = CG_ITERATIONS,
                             rtol: float = CG_RTOL) -> torch.Tensor:
    """Solve (diag(w) + lam L) x = rhs by Jacobi-preconditioned CG, every shape and coordinate at once.

    w (B, V) positive, rhs and x0 (B, V, 3) -> x (B, V, 3); adjacency: :func:`adjacency_matrix`
    (built here when None).  The matrix is symmetric positive definite for w > 0 and lam >= 0;
    iteration stops when every residual is below rtol of its right-hand side (preconditioned norm).
    """
    adjacency = adjacency_matrix(topo, rhs.dtype) if adjacency is None else adjacency
    deg = topo.degree.to(rhs.dtype).view(1, -1, 1)
    diag = w.unsqueeze(-1) + lam * deg

    def apply(v: torch.Tensor) -> torch.Tensor:
        return diag * v - lam * _neighbour_sum(adjacency, v)

    x = x0.clone()
    r = rhs - apply(x)
    z = r / diag
    p = z.clone()
    rz = (r * z).sum(1, keepdim=True)  # (B, 1, 3): one CG per shape and coordinate
    stop = rtol**2 * (rhs * rhs / diag).sum(1, keepdim=True).clamp_min(1e-30)
    for _ in range(iters):
        if bool((rz <= stop).all()):
            break
        ap = apply(p)
        alpha = rz / (p * ap).sum(1, keepdim=True).clamp_min(1e-30)
        x = x + alpha * p
        r = r - alpha * ap
        z = r / diag
        rz_new = (r * z).sum(1, keepdim=True)
        p = z + (rz_new / rz.clamp_min(1e-30)) * p
        rz = rz_new
    return x
