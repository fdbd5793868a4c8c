"""Borders of open surfaces: a mesh's boundary vertices, and the samples that lie on a border.

Why: a face mask is an open surface whose borders (its outline, the mouth and eye openings) move
with the expression.  Where the jaw opens, the skin slides along itself and nearest-point matches
cannot see it, but the lower lip's border and the chin's outline move with the jaw.  Matching the
template's border vertices to the target's border samples gives the kernel that motion; the target
is still only an unordered set of samples with normals.

A sample lies on a border when its neighbours, seen in its tangent plane, leave an angular gap
wider than ``gap_degrees``: inside the surface the neighbours surround it, on a border they fill
a half-disk (a gap of 180 degrees).  With about 25 neighbours an interior sample's widest gap
rarely exceeds 150 degrees: about 0.1-0.2% of the interior samples of a uniformly sampled square
(tests/test_borders.py bounds it at 0.3%), and the matches' outward-direction test refuses most.

Letters: V vertices, F faces, M samples.  Units: the data's.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

# Median depth of the samples found on a border, in neighbourhood radii: 0.10-0.12 on uniformly
# sampled straight borders at 3,000-20,000 samples (tests/test_borders.py checks it at 8,000).
BORDER_DEPTH = 0.11
# Passes of `smooth_along_border` per step: on four shared expressions the border's zig-zag (mean
# distance of a border vertex from its two neighbours' midpoint) fell from 1.5-1.7x the true
# border's to 1.1x, at the same per-vertex error (data_specs/README.md, "Border matches").
BORDER_SMOOTHING_PASSES = 4
# Each step's border pulls (the kernel's) are this share of the new ones and the rest of the
# previous step's: with 1 (no memory) the trajectories' path length over their straight-line
# length rose to 2.00 on eyeBlink_L and 1.75 on combo_038 (1.07 / 1.15 without border matches);
# with 0.1, 1.33 / 1.26, the error within 0.025 (0.03: 1.40 / 1.32).
BORDER_PULL_MEMORY = 0.1
# A border vertex's own pull goes to the nearest of this many border points that faces its way.
OWN_CANDIDATES = 8


def mesh_border_vertices(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """(V,) bool: the vertices on an edge that only one face uses (faces (F, 3) int)."""
    border = np.zeros(n_vertices, dtype=bool)
    border[border_edges(faces)[0].ravel()] = True
    return border


def sample_borders(points: np.ndarray, normals: np.ndarray, neighbours: int = 25,
                   gap_degrees: float = 150.0, tree: cKDTree | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Which samples (M, 3) with unit normals (M, 3) lie on a border of the surface, and where it faces.

    Returns: on_border (M,) bool; outward (M, 3) the unit tangent direction through the middle of
    each sample's widest gap (for a border sample: away from the surface, across the border);
    edge (M, 3) each sample moved outward onto the border it sees (for the border samples).

    The neighbourhood is a ball whose radius is the median distance to the ``neighbours``-th
    nearest sample (so the test does not depend on the data's scale or sample count); a sample is
    on a border when its neighbours' directions in its tangent plane leave a gap > gap_degrees.
    tree: a KD-tree over points, when one exists.
    """
    points = np.asarray(points, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    normals = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-30)
    m = len(points)
    if m <= neighbours:
        raise ValueError(f"sample_borders: {m} samples, need more than neighbours = {neighbours}")
    tree = cKDTree(points) if tree is None else tree
    k = min(2 * neighbours, m - 1)
    dist, idx = tree.query(points, k + 1)
    dist, idx = dist[:, 1:], idx[:, 1:]
    radius = float(np.median(dist[:, neighbours - 1]))
    inside = (dist <= radius) & (dist > 0)
    # an orthonormal tangent frame (e1, e2) per sample
    helper = np.where(np.abs(normals[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    e1 = np.cross(normals, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(normals, e1)
    rel = points[idx] - points[:, None]
    angle = np.arctan2(np.einsum("mkc,mc->mk", rel, e2), np.einsum("mkc,mc->mk", rel, e1))
    angle = np.sort(np.where(inside, angle, np.inf), axis=1)  # the neighbours first, in order
    count = inside.sum(1)
    last = np.take_along_axis(angle, np.maximum(count - 1, 0)[:, None], axis=1)[:, 0]
    with np.errstate(invalid="ignore"):  # inf - inf past the last neighbour (or with none)
        steps = np.diff(angle, axis=1)
        wrap = angle[:, 0] + 2.0 * np.pi - last
    steps[~np.isfinite(steps)] = 0.0  # a step that leaves the neighbours
    widest = steps.argmax(1)
    inner = steps[np.arange(m), widest]
    start = np.where(wrap >= inner, last, angle[np.arange(m), widest])
    gap = np.where(count >= 3, np.maximum(inner, wrap), 2.0 * np.pi)
    middle = np.where(count >= 3, start + 0.5 * gap, 0.0)
    outward = np.cos(middle)[:, None] * e1 + np.sin(middle)[:, None] * e2
    # The border itself lies beyond the samples that see it: by BORDER_DEPTH radii at the median.
    to_edge = BORDER_DEPTH * radius
    # a sample with under 3 neighbours has no direction to face: not taken for a border
    return (gap > np.radians(gap_degrees)) & (count >= 3), outward, points + to_edge * outward


def mesh_border_outward(vertices: np.ndarray, faces: np.ndarray, border_faces: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """(V, 3) unit outward directions at the border vertices (0 elsewhere): per border edge the
    direction in its face's plane, perpendicular to the edge and away from the face, summed at
    both ends.  border_faces: :func:`border_edges`' (edges (E, 2), their opposite vertices (E,))."""
    edges, opposite = border_faces
    a, b, c = vertices[edges[:, 0]], vertices[edges[:, 1]], vertices[opposite]
    along = (b - a) / np.maximum(np.linalg.norm(b - a, axis=1, keepdims=True), 1e-30)
    away = 0.5 * (a + b) - c
    away -= np.einsum("ec,ec->e", away, along)[:, None] * along
    away /= np.maximum(np.linalg.norm(away, axis=1, keepdims=True), 1e-30)
    out = np.zeros_like(vertices)
    np.add.at(out, edges[:, 0], away)
    np.add.at(out, edges[:, 1], away)
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    return np.where(norm > 1e-12, out / np.maximum(norm, 1e-30), 0.0)


def border_edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The edges (E, 2) that only one face uses, and that face's third vertex (E,)."""
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    opposite = np.concatenate([faces[:, 2], faces[:, 0], faces[:, 1]])
    key = np.sort(edges, axis=1)
    _, inverse, count = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    once = count[inverse.ravel()] == 1
    return edges[once], opposite[once]


def border_anchors(x_border: np.ndarray, x_outward: np.ndarray, edge: np.ndarray, edge_outward: np.ndarray,
                   edge_tree: cKDTree, reverse_weight: float, min_agreement: float = 0.8,
                   across_only: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Border matches as per-vertex quadratic anchors: sum_p w_p |x_p - q_p|^2 over the border vertices.

    Every target border point pulls its nearest template border vertex toward it with weight
    ``reverse_weight``, if their outward directions agree (dot >= min_agreement: an upper lid's
    border is not pulled onto the lower lid's, an eye's not onto the outline's).  A vertex that
    one or more accepted points pull is also pulled, with weight 1, toward its own nearest border
    point among the OWN_CANDIDATES nearest whose outward direction agrees (none agreeing: no such
    pull); a vertex that no point pulls gets weight 0 (a closed mouth has no border to match).
    across_only: each pull moves the vertex only across the border (along the point's outward
    direction) and does not pull it along the border, which the sparse border points cannot place.

    Args: x_border (Vb, 3) the template's border vertices now, x_outward (Vb, 3) their outward
        directions (:func:`mesh_border_outward`); edge (Mb, 3) the target's border points and
        edge_outward (Mb, 3) theirs (:func:`sample_borders`), edge_tree a KD-tree over edge.
    Returns: q (Vb, 3) anchor positions, w (Vb,) weights (0 where no point pulls).
    """
    vb = len(x_border)
    w = np.zeros(vb)
    q = x_border.copy()
    if vb == 0 or len(edge) == 0:
        return q, w

    def anchor(x: np.ndarray, point: np.ndarray, outward: np.ndarray) -> np.ndarray:
        if not across_only:
            return point
        return x - np.einsum("mc,mc->m", x - point, outward)[:, None] * outward

    _, nearest_vertex = cKDTree(x_border).query(edge)
    accepted = np.flatnonzero(np.einsum("mc,mc->m", x_outward[nearest_vertex], edge_outward) >= min_agreement)
    pulled = nearest_vertex[accepted]
    count = np.bincount(pulled, minlength=vb).astype(np.float64)
    pulled_to = np.zeros_like(x_border)
    np.add.at(pulled_to, pulled, anchor(x_border[pulled], edge[accepted], edge_outward[accepted]))
    matched = np.flatnonzero(count > 0)
    k = min(OWN_CANDIDATES, len(edge))
    _, candidates = edge_tree.query(x_border[matched], k)
    candidates = candidates.reshape(len(matched), k)
    agrees = np.einsum("vkc,vc->vk", edge_outward[candidates], x_outward[matched]) >= min_agreement
    has_own = agrees.any(1)
    nearest_edge = candidates[np.arange(len(matched)), agrees.argmax(1)]  # the nearest that agrees
    own = anchor(x_border[matched], edge[nearest_edge], edge_outward[nearest_edge]) * has_own[:, None]
    w[matched] = has_own + reverse_weight * count[matched]
    q[matched] = (own + reverse_weight * pulled_to[matched]) / np.maximum(w[matched, None], 1e-300)
    q[w == 0] = x_border[w == 0]  # reverse_weight 0 and nothing agreeing of its own
    return q, w


def smooth_along_border(q: np.ndarray, w: np.ndarray, x_border: np.ndarray, pairs: np.ndarray,
                        passes: int) -> np.ndarray:
    """The anchors' pulls q - x averaged with their neighbours' along the border, `passes` times.

    Why: each border point is found to within a fraction of the sample spacing, so neighbouring
    vertices are pulled by different amounts and the border zig-zags; the true motion of a border
    is smooth along it.  pairs (P, 2): border-vertex neighbour pairs (indices into x_border, both
    directions); w (Vb,) the anchors' weights, which also weigh the average (0: no pull to share).
    Returns q (Vb, 3) with the smoothed pulls (a vertex without a pull of its own gets its
    neighbours', which the kernel ignores: its weight stays 0).
    """
    pull = (q - x_border) * w[:, None]
    weight = w.copy()
    for _ in range(passes):
        pull_sum, weight_sum = pull.copy(), weight.copy()
        np.add.at(pull_sum, pairs[:, 0], pull[pairs[:, 1]])
        np.add.at(weight_sum, pairs[:, 0], weight[pairs[:, 1]])
        degree = 1.0 + np.bincount(pairs[:, 0], minlength=len(w))
        pull, weight = pull_sum / degree[:, None], weight_sum / degree
    out = q.copy()
    has = weight > 0
    out[has] = x_border[has] + pull[has] / weight[has, None]
    return out
