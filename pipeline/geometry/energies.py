"""The shape regularisers of the paper's Section 2.2, exactly as written there (sum reductions).

Every term comes as a pair:

* ``<term>(x, ...) -> (B,)``: its value per shape, written with differentiable torch ops
  (used by tests, the naive benchmark baseline and for logging);
* ``<term>_grad(x, ...) -> (B, V, 3)``: its gradient in closed form, which is what the DDK uses
  (autograd would rebuild a graph every step for what is a handful of gathers and scatters).

Nearest-neighbour assignments (chamfer, normal, potential) are inputs: they are piecewise
constant in x, computed by :mod:`pipeline.geometry.neighbors`, and carry no gradient.

Letters: B shapes, V deformed vertices, M target points, E edges, k neighbours.
Units: coordinates in the normalised frame of the data; every value is a squared length
(chamfer, normal, laplacian, edge) or dimensionless (potential).
"""

from __future__ import annotations

import torch

from .topology import MeshTopology


def gather_points(points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """points (B, M, 3), idx (B, N) int64 -> (B, N, 3) with out[b, n] = points[b, idx[b, n]]."""
    return torch.gather(points, 1, idx.unsqueeze(-1).expand(-1, -1, points.shape[-1]))


def add_rows(values: torch.Tensor, idx: torch.Tensor, n_rows: int) -> torch.Tensor:
    """Sum values (B, N, C) into rows idx (N,) (shared by the batch) of a (B, n_rows, C) zero tensor.

    The same sum as ``zeros.index_add_(1, idx, values)``, done as one index_add_ along dim 0 of
    the flattened batch: torch's CPU index_add_ is ~10x slower along an inner dimension.
    """
    B, N, C = values.shape
    rows = idx if B == 1 else (torch.arange(B, device=idx.device).view(B, 1) * n_rows + idx.view(1, N)).reshape(-1)
    out = values.new_zeros((B * n_rows, C)).index_add_(0, rows, values.reshape(B * N, C))
    return out.view(B, n_rows, C)


def _scatter_rows(values: torch.Tensor, idx: torch.Tensor, n_rows: int) -> torch.Tensor:
    """Sum values (B, N, 3) into rows idx (B, N) of a (B, n_rows, 3) zero tensor."""
    out = values.new_zeros((values.shape[0], n_rows, values.shape[-1]))
    return out.scatter_add_(1, idx.unsqueeze(-1).expand_as(values), values)


# ---- chamfer ----------------------------------------------------------------------------------
def chamfer(x: torch.Tensor, y: torch.Tensor, idx_xy: torch.Tensor, idx_yx: torch.Tensor) -> torch.Tensor:
    """l_c = sum_p min_q |p - q|^2 + sum_q min_p |p - q|^2, per shape.

    Args:
        x: (B, V, 3) deformed shape P; y: (B, M, 3) target points Q.
        idx_xy: (B, V) nearest q of every p; idx_yx: (B, M) nearest p of every q.
    Returns: (B,)
    """
    forward = ((x - gather_points(y, idx_xy)) ** 2).sum((-1, -2))
    backward = ((y - gather_points(x, idx_yx)) ** 2).sum((-1, -2))
    return forward + backward


def chamfer_grad(x: torch.Tensor, y: torch.Tensor, idx_xy: torch.Tensor, idx_yx: torch.Tensor) -> torch.Tensor:
    """d l_c / d x: 2 (p - q(p)) plus, for every q whose nearest point is p, 2 (p - q). (B, V, 3)."""
    grad = 2.0 * (x - gather_points(y, idx_xy))
    return grad + _scatter_rows(2.0 * (gather_points(x, idx_yx) - y), idx_yx, x.shape[1])


# ---- normal consistency ------------------------------------------------------------------------
def normal_consistency(x: torch.Tensor, topo: MeshTopology, normals: torch.Tensor) -> torch.Tensor:
    """l_n = sum_p sum_{k in N(p)} <p - k, n_q(p)>^2 (Pixel2Mesh), per shape.

    Args:
        x: (B, V, 3); normals: (B, V, 3) the target normal at the target point nearest to each p
            (``gather_points(target_normals, idx_xy)``), unit length.
    Returns: (B,)
    """
    p, k = topo.pairs[:, 0], topo.pairs[:, 1]
    s = ((x[:, p] - x[:, k]) * normals[:, p]).sum(-1)  # (B, 2E)
    return (s**2).sum(-1)


def normal_consistency_grad(x: torch.Tensor, topo: MeshTopology, normals: torch.Tensor) -> torch.Tensor:
    p, k = topo.pairs[:, 0], topo.pairs[:, 1]
    n_p = normals[:, p]
    g = 2.0 * ((x[:, p] - x[:, k]) * n_p).sum(-1, keepdim=True) * n_p  # (B, 2E, 3)
    return add_rows(torch.cat([g, -g], 1), torch.cat([p, k]), x.shape[1])


# ---- Laplacian -----------------------------------------------------------------------------------
def laplacian_coordinates(x: torch.Tensor, topo: MeshTopology) -> torch.Tensor:
    """Uniform Laplacian coordinates delta_p = p - mean_{k in N(p)} k. (B, V, 3)."""
    p, k = topo.pairs[:, 0], topo.pairs[:, 1]
    neighbour_sum = add_rows(x[:, k], p, x.shape[1])
    return x - neighbour_sum / topo.degree.to(x.dtype).view(1, -1, 1)


def laplacian(x: torch.Tensor, topo: MeshTopology, delta_ref: torch.Tensor) -> torch.Tensor:
    """l_l = sum_p |delta'_p - delta_p|^2 with delta' of x and delta = delta_ref (B, V, 3) the
    Laplacian coordinates of the reference shape (before the deformation). Returns (B,)."""
    return ((laplacian_coordinates(x, topo) - delta_ref) ** 2).sum((-1, -2))


def laplacian_grad(x: torch.Tensor, topo: MeshTopology, delta_ref: torch.Tensor) -> torch.Tensor:
    # l = |L x - d|^2 with L = I - W (W row-normalised adjacency): grad = 2 L^T r = 2 (r - W^T r).
    p, k = topo.pairs[:, 0], topo.pairs[:, 1]
    r = laplacian_coordinates(x, topo) - delta_ref
    w_r = r[:, p] / topo.degree.to(x.dtype)[p].view(1, -1, 1)
    return 2.0 * (r - add_rows(w_r, k, x.shape[1]))


# ---- edge length ---------------------------------------------------------------------------------
def edge_length(x: torch.Tensor, topo: MeshTopology, weights: torch.Tensor | None = None) -> torch.Tensor:
    """l_e = sum over unique mesh edges (p, k) of w_e |p - k|^2, per shape (w_e = 1 without
    `weights` (B, E), in topo.edges order). Returns (B,).

    The paper writes sum_p sum_{k in N(p)}, which counts every edge twice; we count it once
    (the factor 2 is absorbed in lambda_e) so that the value is the plain sum over edges.
    """
    i, j = topo.edges[:, 0], topo.edges[:, 1]
    squared = ((x[:, i] - x[:, j]) ** 2).sum(-1)
    return (squared if weights is None else weights * squared).sum(-1)


def edge_length_grad(x: torch.Tensor, topo: MeshTopology, weights: torch.Tensor | None = None) -> torch.Tensor:
    """Gradient (B, V, 3) of `edge_length`: 2 w_e (p - k) at p, its negative at k."""
    i, j = topo.edges[:, 0], topo.edges[:, 1]
    g = 2.0 * (x[:, i] - x[:, j])
    if weights is not None:
        g = weights.unsqueeze(-1).to(x.dtype) * g
    return add_rows(torch.cat([g, -g], 1), torch.cat([i, j]), x.shape[1])


def off_target_ramp(distance: torch.Tensor, spacing: torch.Tensor | float,
                    start: float = 2.0, end: float = 4.0) -> torch.Tensor:
    """How far off its target each vertex is, in [0, 1]: 0 within `start` sample spacings of its
    nearest target point, 1 beyond `end`, linear between. distance: (B, V); spacing: the targets'
    sample spacing, a float or (B, 1), the same unit."""
    return ((distance / spacing - start) / (end - start)).clamp(0.0, 1.0)


def slack_edge_factors(off: torch.Tensor, topo: MeshTopology, factor: float) -> torch.Tensor:
    """Edge weight factors (B, E): 1 on an edge with both ends on the target, `factor` on one with
    an end fully off it (`off_target_ramp` of the ends, the larger one), linear between."""
    i, j = topo.edges[:, 0], topo.edges[:, 1]
    return 1.0 - (1.0 - factor) * torch.maximum(off[:, i], off[:, j])


# ---- potential energy ----------------------------------------------------------------------------
def potential(x: torch.Tensor, knn_idx: torch.Tensor) -> torch.Tensor:
    """l_p = sum_p sum_{k in kNN(p)} 1 / (1 + |p - k|^2), per shape.

    Args:
        x: (B, V, 3); knn_idx: (B, V, k) the k nearest other points of each p (edges or not).
    Returns: (B,)
    """
    B, V, k = knn_idx.shape
    nb = gather_points(x, knn_idx.reshape(B, V * k)).reshape(B, V, k, 3)
    d2 = ((x.unsqueeze(2) - nb) ** 2).sum(-1)
    return (1.0 / (1.0 + d2)).sum((-1, -2))


def potential_grad(x: torch.Tensor, knn_idx: torch.Tensor) -> torch.Tensor:
    B, V, k = knn_idx.shape
    flat = knn_idx.reshape(B, V * k)
    diff = x.unsqueeze(2) - gather_points(x, flat).reshape(B, V, k, 3)  # p - k
    d2 = (diff**2).sum(-1, keepdim=True)
    g = -2.0 * diff / (1.0 + d2) ** 2  # d/dp of 1/(1+|p-k|^2); the neighbour gets the opposite
    return g.sum(2) - _scatter_rows(g.reshape(B, V * k, 3), flat, V)


# ---- smoothing ---------------------------------------------------------------------------------
def vertex_normals(x: torch.Tensor, topo: MeshTopology) -> torch.Tensor:
    """Area-weighted unit vertex normals of x (B, V, 3) on topo's faces. (B, V, 3); zero at a vertex
    whose faces are all degenerate."""
    f = topo.faces
    a, b, c = x[:, f[:, 0]], x[:, f[:, 1]], x[:, f[:, 2]]
    face_n = torch.cross(b - a, c - a, dim=-1)  # length = twice the area: area weighting for free
    n = add_rows(torch.cat([face_n, face_n, face_n], 1), torch.cat([f[:, 0], f[:, 1], f[:, 2]]), x.shape[1])
    return n / n.norm(dim=-1, keepdim=True).clamp_min(1e-30)


# the area-weighted relaxation's weights are clipped to within this factor of the shape's median
# vertex area: a sphere shrunk into a small ball inside the target and grown out again (the
# inside-out levels) has vertex areas apart by orders of magnitude, and unclipped weights crumple it
# (ogre: 41% of its faces inverted; 0.78% clipped at 4)
AREA_WEIGHT_RATIO = 4.0


def vertex_areas(x: torch.Tensor, topo: MeshTopology) -> torch.Tensor:
    """A third of the area of every face around each vertex of x (B, V, 3): (B, V), in squared units."""
    f = topo.faces
    a, b, c = x[:, f[:, 0]], x[:, f[:, 1]], x[:, f[:, 2]]
    third = torch.cross(b - a, c - a, dim=-1).norm(dim=-1, keepdim=True) / 6.0  # (B, F, 1)
    return add_rows(torch.cat([third, third, third], 1), torch.cat([f[:, 0], f[:, 1], f[:, 2]]), x.shape[1])[..., 0]


def tangential_relaxation(x: torch.Tensor, topo: MeshTopology, weights: str = "uniform",
                          density: torch.Tensor | None = None) -> torch.Tensor:
    """The tangential part of the umbrella vector (mean of the neighbours minus p) at every vertex of
    x (B, V, 3): the move that evens out the vertex spacing along the surface without changing its
    shape to first order (the normal part, which would shrink the mesh, is removed). (B, V, 3).
    weights "area": the neighbours' mean weighted by their `vertex_areas` (clipped to within
    AREA_WEIGHT_RATIO of the median), so that a vertex moves toward sparse neighbours and the area
    per vertex evens out (the tangential relaxation of isotropic remeshing, Botsch and Kobbelt
    2004); "feature": those clipped areas times `density` (B, V), the vertex density asked for
    at each vertex (:func:`.feature_size.density_factors`); "uniform": equal weights."""
    if weights == "feature" and density is None:
        raise ValueError("tangential_relaxation: weights 'feature' needs the vertex density (B, V)")
    if weights in ("area", "feature"):
        p, k = topo.pairs[:, 0], topo.pairs[:, 1]
        area = vertex_areas(x, topo)
        median = area.median(dim=1, keepdim=True).values
        area = torch.minimum(torch.maximum(area, median / AREA_WEIGHT_RATIO), median * AREA_WEIGHT_RATIO)
        if weights == "feature":
            area = area * density
        w = area[:, k, None]  # (B, 2E, 1)
        total = add_rows(w, p, x.shape[1]).clamp_min(1e-300)
        umbrella = add_rows(w * x[:, k], p, x.shape[1]) / total - x
    else:
        umbrella = -laplacian_coordinates(x, topo)
    n = vertex_normals(x, topo)
    return umbrella - (umbrella * n).sum(-1, keepdim=True) * n


def smooth_over_graph(field: torch.Tensor, neighbours: torch.Tensor, passes: int) -> torch.Tensor:
    """`passes` rounds of f <- (f + mean of f over each vertex's neighbours) / 2.

    field (B, V, C); neighbours (V, k) int64, the same graph for the whole batch.  A constant
    field is unchanged; the highest graph frequencies are damped most.
    """
    V, k = neighbours.shape
    flat = neighbours.reshape(-1)
    for _ in range(passes):
        field = 0.5 * field + 0.5 * field[:, flat].reshape(field.shape[0], V, k, field.shape[-1]).mean(2)
    return field


# ---- metric form ---------------------------------------------------------------------------------
def chamfer_mean(d2_xy: torch.Tensor, d2_yx: torch.Tensor) -> torch.Tensor:
    """Mean-reduced chamfer (the PointFlow/metrics form) from squared NN distances (B, V), (B, M): (B,)."""
    return d2_xy.mean(-1) + d2_yx.mean(-1)
