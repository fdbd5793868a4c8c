"""A linear shape basis (a rig's blendshapes) fitted to unordered surface samples.

Why: a face's expression moves the skin mostly along itself (#14: 86% of the motion of the
shared expressions, median), and unordered surface samples do not show that motion: a vertex
that slides along the target's surface fits them as well as one that stays. A rig does: its
shapes say how every vertex moves with the expression. Fitted to the samples, the rig's best
combination is where the kernel's ARAP term is measured from (`DeformationKernel`'s
reference), so the kernel keeps the rig's motion along the skin and fits only what the rig
cannot express.

The fit is iterative closest points restricted to the basis::

    x(w) = t + D w,    D = [s_1 - t, ..., s_K - t] (3V, K),    lo <= w_k <= hi

Each iteration matches x(w) to the samples (nearest in (position, normal_weight * normal), both
ways, as the face kernel does), then solves the matches' squared distances to the samples'
tangent planes (`_match_equations`) for w within the bounds (a K-dimensional box-constrained
least squares problem). The first ``early_fraction`` of the iterations give the reverse matches
``early_reverse_weight``: every sample pulls its nearest vertex, which is what moves the basis
toward parts of the target the template does not cover (an open mouth); afterwards
``reverse_weight``, the kernel's own. The bounds matter: without them the weights of a rig's
shapes trade off against each other (measured in a first prototype on 12 of the shared
combinations: mean error / displacement 0.252 unbounded against 0.166 within [0, 1]).

Letters: V vertices, K basis shapes, M samples. Units: the template's (normalized) frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sl
import torch
from scipy.optimize import lsq_linear
from scipy.spatial import cKDTree

from .arap_cpu import CompiledArap
from .kd_lists import NearestInMoving, NearestOfMoving
from .surface import point_chamfer

# The reverse matches' weight over the first iterations of a fit (see the module docstring).
EARLY_REVERSE_WEIGHT = 1.0
EARLY_FRACTION = 0.5
# The fit's matches are measured to the samples' tangent planes only (`_match_equations`): on 14
# of the shared combinations fitted alone, median error / displacement 0.044 (120 iterations),
# against 0.081 with a fifth of point-to-point (60 iterations) and 0.095 with the kernel's anchors
# at the current positions (120).
FIT_POINT_TO_PLANE = 1.0
# A first fit within this many times the sampling floor needs no restarts: the true expressions
# themselves score 1.02-1.10x against their samples; combo_003's stuck first fit scored 1.57x its truth's (a prototype).
RESTART_ABOVE = 1.1
SCREEN_STRIDE = 4  # the restarts' screening looks at every 4th vertex and sample
RIDGE = 1e-9  # relative to the mean diagonal: keeps the normal equations of a repeated shape solvable


@dataclass(frozen=True)
class BasisFit:
    weights: np.ndarray  # (K,) within the bounds
    vertices: np.ndarray  # (V, 3) t + D w
    chamfer: float  # mean-reduced, squared distances, both ways, against the samples
    template_chamfer: float  # the same for the template itself (w = 0)


def basis_deltas(template: np.ndarray, shapes: np.ndarray) -> np.ndarray:
    """D (3V, K) float64: shape k minus the template, flattened (x, y, z per vertex) in column k.
    template (V, 3), shapes (K, V, 3)."""
    shapes = np.asarray(shapes, dtype=np.float64)
    if shapes.ndim != 3 or shapes.shape[1:] != np.shape(template):
        raise ValueError(f"shape basis: expected shapes (K, {len(template)}, 3), got {shapes.shape}")
    return (shapes - np.asarray(template, np.float64)[None]).reshape(len(shapes), -1).T.copy()


def bounded_least_squares(gram: np.ndarray, rhs: np.ndarray, lower: float, upper: float) -> np.ndarray:
    """argmin over lower <= w <= upper of w^T G w - 2 rhs^T w, G (K, K) symmetric positive
    semi-definite: solved as min |R w - R^-T rhs|^2 with G + ridge = R^T R (K-dimensional, so
    the 3V rows of the anchors never enter the box-constrained solver)."""
    k = len(gram)
    r = sl.cholesky(gram + RIDGE * max(np.trace(gram) / max(k, 1), 1e-300) * np.eye(k))
    c = sl.solve_triangular(r, rhs, trans="T")
    return lsq_linear(r, c, bounds=(lower, upper), method="bvls").x


def fit_basis(arap: CompiledArap, deltas: np.ndarray, points: np.ndarray, normals: np.ndarray, *,
              iterations: int, lower: float, upper: float, reverse_weight: float, normal_weight: float,
              point_to_plane: float = FIT_POINT_TO_PLANE, early_reverse_weight: float = EARLY_REVERSE_WEIGHT,
              early_fraction: float = EARLY_FRACTION, start: np.ndarray | None = None) -> BasisFit:
    """Fit the basis weights to one target's samples (see the module docstring), from the
    weights `start` (K,) (default 0: the template).

    arap: the template's compiled helpers (its vertices are t; they give the vertex normals);
    deltas (3V, K) from :func:`basis_deltas`; points, normals (M, 3) the target's samples and
    their unit normals; lower < upper: the weights' bounds.
    """
    t = arap.template
    n_vertices, k = t.shape[0], deltas.shape[1]
    by_vertex = deltas.reshape(n_vertices, 3, k)
    points = np.ascontiguousarray(points, dtype=np.float64)
    normals = np.ascontiguousarray(normals, dtype=np.float64)
    queries = np.concatenate([points, normal_weight * normals], 1) if normal_weight > 0 else points
    forward, reverse = NearestOfMoving(queries, cKDTree(queries)), NearestInMoving(queries)
    weights = np.zeros(k) if start is None else np.clip(np.asarray(start, np.float64), lower, upper)
    early = int(round(early_fraction * iterations))
    for begin, end, rw in ((0, early, early_reverse_weight), (early, iterations, reverse_weight)):
        # Within a phase an iteration is a fixed function of the weights, so once they repeat
        # those of the last iteration (a fixed point) or of the one before (matches switching back
        # and forth), the phase's last weights are known: the remaining iterations are skipped,
        # with the same result
        last: list[np.ndarray] = []  # the weights of the phase's last two iterations
        for i in range(begin, end):
            x = t + (deltas @ weights).reshape(-1, 3)
            xq = np.concatenate([x, normal_weight * arap.vertex_normals(x)], 1) if normal_weight > 0 else x
            idx_xy, idx_yx = forward.query(xq)[0], reverse.query(xq)[0]
            gram, rhs = _match_equations(t, by_vertex, points, normals, idx_xy, idx_yx, point_to_plane, rw)
            weights = bounded_least_squares(gram, rhs, lower, upper)
            if last and np.array_equal(weights, last[-1]):
                break
            if len(last) == 2 and np.array_equal(weights, last[0]):
                weights = weights if (end - 1 - i) % 2 == 0 else last[1]
                break
            last = [*last[-1:], weights]
    x = t + (deltas @ weights).reshape(-1, 3)
    tree = cKDTree(points)
    return BasisFit(weights, x, point_chamfer(x, points, tree), point_chamfer(t, points, tree))


def _match_equations(t: np.ndarray, by_vertex: np.ndarray, points: np.ndarray, normals: np.ndarray,
                     idx_xy: np.ndarray, idx_yx: np.ndarray, point_to_plane: float,
                     reverse_weight: float) -> tuple[np.ndarray, np.ndarray]:
    """The normal equations (G (K, K), rhs (K,)) of the matches' squared distances as functions
    of the weights, x_p(w) = t_p + D_p w (D_p = by_vertex[p], (3, K)):

    * forward, every vertex p and its matched sample y, n: ``point_to_plane (n . (x_p - y))^2 +
      (1 - point_to_plane) |x_p - y|^2``;
    * reverse, every sample y, n and its matched vertex p: ``reverse_weight (n . (x_p - y))^2``.

    Distances to the samples' tangent planes, not to anchors at the current positions: a
    vertex moving along the surface costs nothing, so the fit converges along the skin instead of
    being held where it is (point-to-point reverse pulls, each vertex toward the mean of the
    samples nearest it, bias a rig's gathering of the skin toward an even spread: measured on a
    sheet whose skin gathers into a bump, weight 0.71 fitted for a true 0.9)."""
    y, n = points[idx_xy], normals[idx_xy]
    k = by_vertex.shape[2]
    blocks = [(np.matmul(n[:, None, :], by_vertex)[:, 0], np.einsum("vc,vc->v", n, y - t), point_to_plane)]
    if point_to_plane < 1:
        blocks.append((by_vertex.reshape(-1, k), (y - t).ravel(), 1 - point_to_plane))
    if reverse_weight > 0:
        blocks.append((np.matmul(normals[:, None, :], by_vertex[idx_yx])[:, 0],
                       np.einsum("mc,mc->m", normals, points - t[idx_yx]), reverse_weight))
    # the rows in column-major order, so that the product below reads (K, N) rows: 1.6x faster
    a = np.empty((sum(len(rows) for rows, _, _ in blocks), k), order="F")
    b = np.empty(len(a))
    start = 0
    for rows, values, weight in blocks:
        a[start:start + len(rows)] = rows * np.sqrt(weight)
        b[start:start + len(rows)] = values * np.sqrt(weight)
        start += len(rows)
    # torch's product, not numpy's: it keeps to the threads the run was given (torch.set_num_threads,
    # `--workers`), where BLAS's own threads oversubscribe the cores of parallel `--jobs` (measured
    # 26 s per face in a 2-job run against 7 s with one BLAS thread each)
    at = torch.from_numpy(a.T)  # (K, N), C-contiguous
    return (at @ at.T).numpy(), (at @ torch.from_numpy(b)).numpy()


def best_basis_fit(arap: CompiledArap, deltas: np.ndarray, points: np.ndarray, normals: np.ndarray, *,
                   restarts: int, good_enough: float = 0.0, **settings) -> BasisFit:
    """:func:`fit_basis` from the template and from `restarts` more starts, the fit nearest the
    samples (chamfer) kept. The starts are the single basis shapes at weights 1/2 and 1 (or the
    bounds' middle and upper end) that are themselves nearest the samples.

    Why: the fit descends to the nearest minimum, and an open mouth fitted from a closed one can
    end in another mouth shape (on the shared combo_003, jawOpen + mouthLeft: error /
    displacement 0.71 from the template alone, 0.01 with 3 restarts; over the 40 combinations the
    mean falls from 0.083 to 0.065). good_enough: a chamfer at or under which the first fit is
    kept without restarts (the kernel passes RESTART_ABOVE times the sampling floor)."""
    best = fit_basis(arap, deltas, points, normals, **settings)
    if restarts <= 0 or best.chamfer <= good_enough:
        return best
    t, k = arap.template, deltas.shape[1]
    lower, upper = settings["lower"], settings["upper"]
    # screened on every SCREEN_STRIDE-th vertex and sample: a ranking, not a fit (16x cheaper)
    few_points = points[::SCREEN_STRIDE]
    tree = cKDTree(few_points)
    rows = np.add.outer(3 * np.arange(0, len(t), SCREEN_STRIDE), np.arange(3)).ravel()
    few_deltas, few_t = deltas[rows], t[::SCREEN_STRIDE]
    screened = []
    for index in range(k):
        for weight in (0.5 * (lower + upper), upper):
            start = np.clip(np.zeros(k), lower, upper)
            start[index] = weight
            x = few_t + (few_deltas @ start).reshape(-1, 3)
            screened.append((point_chamfer(x, few_points, tree), index, weight, start))
    screened.sort(key=lambda item: item[:3])
    for _, _, _, start in screened[:restarts]:
        fit = fit_basis(arap, deltas, points, normals, start=start, **settings)
        if fit.chamfer < best.chamfer:
            best = fit
    return best
