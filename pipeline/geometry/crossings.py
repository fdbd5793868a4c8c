"""Faces of a triangle mesh that cross other faces of it: a compiled test (numba) for the DDK.

The same question as pymeshlab's per-face self-intersection selection, which `ddm-pipeline
quality` counts and :func:`.untangle.self_intersection_mask` wraps, answered without building a
MeshSet: the mesh kernel asks it every few steps (`untangle_every`), where pymeshlab's 17-40 ms per
10k faces was most of the untangling's cost (`python -m bench mesh`: 2.3x faster, the same faces).

Which pairs of faces count:
- faces with no vertex in common: an edge of one passes through the other's interior;
- faces sharing one vertex: the edge opposite it in one passes through the other's interior (two
  triangles that share a vertex and are not coplanar meet in a segment from that vertex, which
  leaves the vertex only through such an edge);
- faces sharing an edge: never (neighbours meet along it);
- a face listed twice (three shared vertices): always, as pymeshlab counts it.

pymeshlab does not count a pair sharing a vertex, this test does (a fan folded over at its
vertex): on the face kernel's final frames of the 40 shared combinations the two differ on 18, by
1-3 faces each (35 faces): each found only here crosses faces that share one vertex with it, and
none is found only by pymeshlab (in the three looked at closely the opposite edge passes well
inside the other face: a true fold). On the shared meshes and the tests' folded spheres the two
agree (2026-12-18).

Touching does not count (an edge ending on the other face, a vertex on a vertex with another
index), nor do coplanar overlaps: an edge parallel to the other face's plane to within 1e-12 of
its size is never crossing, so an exactly planar region, whose in-plane determinants are rounding
noise, has no crossings (`PARALLEL`). Candidate pairs come from a uniform grid over the faces'
bounding boxes, each pair tested once, in the cell that holds the low corner of the two boxes'
overlap. The grid spans the bulk of the faces; cell indices beyond it are clamped to its border
(a monotone map keeps overlapping boxes overlapping), and a face whose box covers more than
`MAX_CELLS_PER_FACE` cells (a vertex flown far off) is tested against every face instead, so the
grid's memory stays bounded. Letters: V vertices, F faces.
"""

from __future__ import annotations

import numba
import numpy as np

PARALLEL = 1e-12  # |det| below this times |edge| |e1| |e2|: the edge is parallel to the face's plane
MAX_CELLS_PER_FACE = 512  # a face covering more grid cells is tested against all faces instead


@numba.njit(inline="always")
def _segment_crosses(x, a, b, p0, p1, p2) -> bool:
    """Whether the segment between vertices a and b of x (V, 3) passes through the interior of the
    triangle of vertices p0 p1 p2 (Moller-Trumbore, every parameter strictly inside: touching does
    not count); False when the segment is parallel to the triangle's plane (`PARALLEL`)."""
    dx, dy, dz = x[b, 0] - x[a, 0], x[b, 1] - x[a, 1], x[b, 2] - x[a, 2]
    e1x, e1y, e1z = x[p1, 0] - x[p0, 0], x[p1, 1] - x[p0, 1], x[p1, 2] - x[p0, 2]
    e2x, e2y, e2z = x[p2, 0] - x[p0, 0], x[p2, 1] - x[p0, 1], x[p2, 2] - x[p0, 2]
    hx, hy, hz = dy * e2z - dz * e2y, dz * e2x - dx * e2z, dx * e2y - dy * e2x
    det = e1x * hx + e1y * hy + e1z * hz
    scale = np.sqrt((dx * dx + dy * dy + dz * dz) * (e1x * e1x + e1y * e1y + e1z * e1z)
                    * (e2x * e2x + e2y * e2y + e2z * e2z))
    if abs(det) <= PARALLEL * scale:
        return False
    inv = 1.0 / det
    sx, sy, sz = x[a, 0] - x[p0, 0], x[a, 1] - x[p0, 1], x[a, 2] - x[p0, 2]
    u = inv * (sx * hx + sy * hy + sz * hz)
    if u <= 0.0 or u >= 1.0:
        return False
    qx, qy, qz = sy * e1z - sz * e1y, sz * e1x - sx * e1z, sx * e1y - sy * e1x
    v = inv * (dx * qx + dy * qy + dz * qz)
    if v <= 0.0 or u + v >= 1.0:
        return False
    t = inv * (e2x * qx + e2y * qy + e2z * qz)
    return 0.0 < t < 1.0


@numba.njit(inline="always")
def _one_side(x, f, i, j) -> bool:
    """Whether the vertices of face i that are not vertices of face j all lie strictly on one side
    of face j's plane (then no edge of i crosses j)."""
    p0, p1, p2 = f[j, 0], f[j, 1], f[j, 2]
    ax, ay, az = x[p1, 0] - x[p0, 0], x[p1, 1] - x[p0, 1], x[p1, 2] - x[p0, 2]
    bx, by, bz = x[p2, 0] - x[p0, 0], x[p2, 1] - x[p0, 1], x[p2, 2] - x[p0, 2]
    nx, ny, nz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    above = below = False
    for c in range(3):
        k = f[i, c]
        if k == p0 or k == p1 or k == p2:
            continue
        side = nx * (x[k, 0] - x[p0, 0]) + ny * (x[k, 1] - x[p0, 1]) + nz * (x[k, 2] - x[p0, 2])
        if side >= 0.0:
            above = True
        if side <= 0.0:
            below = True
    return not (above and below)


@numba.njit(inline="always")
def _edges_cross(x, f, first, second) -> bool:
    """Whether an edge of face `first` with neither end a vertex of face `second` crosses it (all
    three edges, or the one opposite the one shared vertex)."""
    q0, q1, q2 = f[second, 0], f[second, 1], f[second, 2]
    for c in range(3):
        u, w = f[first, c], f[first, (c + 1) % 3]
        if u == q0 or u == q1 or u == q2 or w == q0 or w == q1 or w == q2:
            continue
        if _segment_crosses(x, u, w, q0, q1, q2):
            return True
    return False


@numba.njit(inline="always")
def _faces_cross(x, f, i, j) -> bool:
    """Whether faces i and j of (x (V, 3), f (F, 3)) cross, by the rules of the module docstring."""
    shared = 0  # distinct vertices of face i that face j has too
    for a in range(3):
        if (a >= 1 and f[i, a] == f[i, 0]) or (a == 2 and f[i, 2] == f[i, 1]):
            continue  # a repeated index of a degenerate face counts once
        for b in range(3):
            if f[i, a] == f[j, b]:
                shared += 1
                break
    if shared >= 3:
        return True
    if shared == 2:
        return False
    # faces meet only where each has vertices on both sides of the other's plane
    if _one_side(x, f, i, j) or _one_side(x, f, j, i):
        return False
    return _edges_cross(x, f, i, j) or _edges_cross(x, f, j, i)


@numba.njit(cache=True)
def _crossing_mask(x, f, lo, hi, origin, cell, dims):
    """The crossing mask (F,) of (x (V, 3), f (F, 3)); lo, hi (F, 3) the faces' boxes; the grid's
    cells of side `cell` from `origin` (3,), dims (3,) of them, indices beyond clamped."""
    n_faces = f.shape[0]
    first = np.empty((n_faces, 3), np.int64)
    last = np.empty((n_faces, 3), np.int64)
    large = np.zeros(n_faces, np.bool_)
    counts = np.zeros(dims[0] * dims[1] * dims[2] + 1, np.int64)
    for i in range(n_faces):
        covered = 1
        for a in range(3):
            first[i, a] = min(max(int(np.floor((lo[i, a] - origin[a]) / cell)), 0), dims[a] - 1)
            last[i, a] = min(max(int(np.floor((hi[i, a] - origin[a]) / cell)), 0), dims[a] - 1)
            covered *= last[i, a] - first[i, a] + 1
        if covered > MAX_CELLS_PER_FACE:
            large[i] = True
            continue
        for cx in range(first[i, 0], last[i, 0] + 1):
            for cy in range(first[i, 1], last[i, 1] + 1):
                for cz in range(first[i, 2], last[i, 2] + 1):
                    counts[(cx * dims[1] + cy) * dims[2] + cz + 1] += 1
    offsets = np.cumsum(counts)
    members = np.empty(offsets[-1], np.int64)
    fill = offsets[:-1].copy()
    for i in range(n_faces):
        if large[i]:
            continue
        for cx in range(first[i, 0], last[i, 0] + 1):
            for cy in range(first[i, 1], last[i, 1] + 1):
                for cz in range(first[i, 2], last[i, 2] + 1):
                    c = (cx * dims[1] + cy) * dims[2] + cz
                    members[fill[c]] = i
                    fill[c] += 1
    # the members' boxes and first cells in cell order: the pair loop reads them in sequence
    box = np.empty((len(members), 6))
    low = np.empty((len(members), 3), np.int64)
    for p in range(len(members)):
        i = members[p]
        for a in range(3):
            box[p, a] = lo[i, a]
            box[p, 3 + a] = hi[i, a]
            low[p, a] = first[i, a]
    mask = np.zeros(n_faces, np.bool_)
    for c in range(len(offsets) - 1):
        start, stop = offsets[c], offsets[c + 1]
        if stop - start < 2:
            continue
        cz = c % dims[2]
        cy = (c // dims[2]) % dims[1]
        cx = c // (dims[1] * dims[2])
        for p in range(start, stop):
            i = members[p]
            for r in range(p + 1, stop):
                if (box[p, 0] > box[r, 3] or box[r, 0] > box[p, 3] or box[p, 1] > box[r, 4]
                        or box[r, 1] > box[p, 4] or box[p, 2] > box[r, 5] or box[r, 2] > box[p, 5]):
                    continue
                # test the pair only in the cell of the low corner of the boxes' overlap
                if (max(low[p, 0], low[r, 0]) != cx or max(low[p, 1], low[r, 1]) != cy
                        or max(low[p, 2], low[r, 2]) != cz):
                    continue
                j = members[r]
                if mask[i] and mask[j]:
                    continue
                if _faces_cross(x, f, i, j):
                    mask[i] = True
                    mask[j] = True
    # the few faces too large for the grid, against every face (a pair of two of them once)
    for i in range(n_faces):
        if not large[i]:
            continue
        for j in range(n_faces):
            if j == i or (large[j] and j < i):
                continue
            if (lo[i, 0] > hi[j, 0] or lo[j, 0] > hi[i, 0] or lo[i, 1] > hi[j, 1]
                    or lo[j, 1] > hi[i, 1] or lo[i, 2] > hi[j, 2] or lo[j, 2] > hi[i, 2]):
                continue
            if not (mask[i] and mask[j]) and _faces_cross(x, f, i, j):
                mask[i] = True
                mask[j] = True
    return mask


def _grid(lo: np.ndarray, hi: np.ndarray, cell: float | None = None) -> tuple[np.ndarray, float, np.ndarray]:
    """(origin (3,), cell side, dims (3,) int64) of a grid over the bulk of the boxes lo, hi (F, 3):
    cells about two median faces wide, at most 256 a side, over the boxes' 1st-99th percentiles."""
    origin = np.quantile(lo, 0.01, axis=0)
    top = np.maximum(np.quantile(hi, 0.99, axis=0), origin)
    if cell is None:
        extent = float(np.median((hi - lo).max(axis=1)))
        cell = max(2.0 * extent, float((top - origin).max()) / 256, 1e-12)
    dims = np.minimum(np.floor((top - origin) / cell).astype(np.int64) + 1, 257)
    return origin, float(cell), dims


def require_finite(vertices: np.ndarray) -> None:
    """Raise ValueError naming the first non-finite vertex of vertices (V, 3), if any (a test of
    crossings on NaN coordinates answers nothing meaningful; pymeshlab's reports none at all)."""
    finite = np.isfinite(vertices).all(axis=1)
    if not finite.all():
        bad = int(np.flatnonzero(~finite)[0])
        raise ValueError(f"self-intersection test: vertex {bad} is not finite ({vertices[bad]}); "
                         "the mesh has NaN or inf coordinates")


def crossing_faces(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) bool: the faces that cross another face of the mesh (vertices (V, 3), faces (F, 3)),
    by the rules of the module docstring. Raises ValueError on a non-finite vertex or a face
    index outside the vertices (the compiled loop would read past them)."""
    x = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    require_finite(x)
    if f.ndim != 2 or f.shape[1] != 3 or x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"self-intersection test: needs vertices (V, 3) and faces (F, 3), got {x.shape} and {f.shape}")
    if len(f) == 0:
        return np.zeros(0, dtype=bool)
    if f.min() < 0 or f.max() >= len(x):
        raise ValueError(f"self-intersection test: face indices must lie in [0, {len(x)}), got {f.min()}..{f.max()}")
    corners = x[f]
    lo, hi = corners.min(axis=1), corners.max(axis=1)
    origin, cell, dims = _grid(lo, hi)
    return _crossing_mask(x, f, lo, hi, origin, cell, dims)
