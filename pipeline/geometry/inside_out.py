"""Inside-out coarse-to-fine levels: the flow's levels cut to the target's inside (mesh DDK,
``[ddk] coarse_to_fine_inside``).

Deformed through the levels of the target's conformal flow (:mod:`.scale_space`), the sphere
wraps every level from outside. Where two limbs stand close (beast's legs, ogre's), the flow
fuses them, and the gap between them opens from below as a narrow slot that rises level by
level. The surface spanning the slot's mouth finds its nearest target points on the slot's
walls, not at its top, so it stays: a curtain between the legs (data_specs/README.md, "Sphere to
mesh, inside out").

Inside the target there is no slot: cut to the target's inside, a level's fused legs are two
separate stubs. So the first levels (roundest first) are replaced by their intersection with the
target solid and with a ball about a point deep inside the target, sampled as the target's
samples inside the level and the ball, the level's samples inside the target and the ball, and
the ball's sphere inside both (the largest connected piece kept: a cut can leave a foot apart).
The first of them is that ball alone, at INSCRIBED_FRACTION of the largest ball found inside the
target; the ball then grows geometrically until it holds the whole target, after
BALL_ROWS_FRACTION of the cut levels. The sphere shrinks into the ball and grows out into every
limb on its own, a little per level (without the ball, spot's head, far from its body's centre,
was reached in one level's steps and crumpled).

Grown rows (``[ddk] coarse_to_fine_inside_kind = "grown"``): the flow's levels cut to the inside
drop pieces at the far ends of limbs and retract them in the last cut rows (beast's feet), and the
first uncut level is far from the last cut one. Grown rows do without the flow: row k is the part
of the target's solid within inside distance r_k of the ball's centre (shortest paths through the
solid, over a voxel grid), r_k growing linearly from the ball's radius to the farthest sample's
distance, so each row holds the one before and the last is the whole target. A row is sampled as
the target's samples within r_k and the front, the voxels where the distance crosses r_k moved
onto it along its gradient, as dense as the target's samples. Limbs grow along their length, at
their own thickness.

The inside test counts the crossings of a ray with the faces, signed by the faces' orientation:
the winding number of a closed, outward-oriented mesh about the ray's start, 1 inside, 0
outside, 2 where two parts of the mesh overlap (ogre's hands pressed into its hips), which
counts as inside (the nonzero rule; plain parity would call it outside). Compiled, over the faces
binned on a grid across the ray: exact, about a millisecond per 10k points. The rays run along a
fixed oblique direction, so that no ray runs along an axis-aligned edge or face of a CAD part.
Letters: N query points, V vertices, F faces, M samples. Units: the mesh's own.
"""

from __future__ import annotations

import numba
import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import cKDTree

from .grid_nn import median_spacing
from .surface import face_areas

INSCRIBED_FRACTION = 0.8  # the first cut level is a ball this fraction of the largest ball found inside the target
BALL_ROWS_FRACTION = 0.25  # the cut levels' ball holds the whole target after this share of the cut rows
COMPONENT_SPACINGS = 4.0  # samples this many median spacings apart belong to the same piece of a cut level
VOXEL_SPACINGS = 1.5  # the grown rows' voxel side, in median sample spacings
# the 13 neighbour offsets of a voxel with a positive first nonzero coordinate: the 26 counted once
_HALF_OFFSETS = np.array([o for o in np.ndindex(3, 3, 3) if (np.array(o) - 1).any()]) - 1
_HALF_OFFSETS = _HALF_OFFSETS[[next(c for c in o if c) > 0 for o in _HALF_OFFSETS]]
_CELLS_PER_SIDE = 64  # the face grid across the rays; a face is listed in every cell its shadow's box touches


def _ray_frame() -> np.ndarray:
    """(3, 3) rotation whose third row is the rays' direction: oblique to every axis, with no simple
    ratio between its components (a ray along (1, 2, 3) runs through the diagonals of a box's
    faces, where both faces beside a diagonal count it)."""
    d = np.array([0.3141592653, 0.5772156649, 0.7536313742])
    d /= np.linalg.norm(d)
    a = np.cross(d, [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    return np.stack([a, np.cross(d, a), d])


_FRAME = _ray_frame()


class SolidTest:
    """Which points lie inside the solid bounded by a closed triangle mesh (vertices (V, 3), faces (F, 3))."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        v = np.ascontiguousarray(np.asarray(vertices, np.float64) @ _FRAME.T)
        f = np.ascontiguousarray(np.asarray(faces, np.int64))
        if f.size == 0 or not np.isfinite(v).all():
            raise ValueError("SolidTest: the mesh has no faces or a non-finite vertex")
        self.v, self.f = v, f
        lo, hi = v[:, :2].min(0), v[:, :2].max(0)
        self.origin = lo
        self.cell = float(max((hi - lo).max(), 1e-12) / _CELLS_PER_SIDE) * (1 + 1e-9)
        n = int(np.floor((hi - lo).max() / self.cell)) + 1
        self.n = n
        corners = v[f][:, :, :2]
        first = np.floor((corners.min(1) - lo) / self.cell).astype(np.int64)
        last = np.floor((corners.max(1) - lo) / self.cell).astype(np.int64)
        self.start, self.faces_in_cell = _bin_faces(first, last, n)

    def winding(self, points: np.ndarray) -> np.ndarray:
        """(N,) int64 for points (N, 3): the signed crossings of the ray from each point, the mesh's
        winding number about it (1 inside an outward-oriented closed mesh, 0 outside)."""
        q = np.ascontiguousarray(np.asarray(points, np.float64) @ _FRAME.T)
        return _signed_crossings(q, self.v, self.f, self.origin, self.cell, self.n, self.start, self.faces_in_cell)

    def inside(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool for points (N, 3): inside the solid (a nonzero winding number)."""
        return self.winding(points) != 0


@numba.njit(nogil=True, cache=True)
def _bin_faces(first, last, n):
    counts = np.zeros(n * n + 1, np.int64)
    for t in range(first.shape[0]):
        for i in range(first[t, 0], last[t, 0] + 1):
            for j in range(first[t, 1], last[t, 1] + 1):
                counts[i * n + j + 1] += 1
    start = np.cumsum(counts)
    fill = start[:-1].copy()
    listed = np.empty(start[-1], np.int64)
    for t in range(first.shape[0]):
        for i in range(first[t, 0], last[t, 0] + 1):
            for j in range(first[t, 1], last[t, 1] + 1):
                listed[fill[i * n + j]] = t
                fill[i * n + j] += 1
    return start, listed


@numba.njit(nogil=True, cache=True)
def _signed_crossings(q, v, f, origin, cell, n, start, listed):
    out = np.zeros(q.shape[0], np.int64)
    for k in range(q.shape[0]):
        i = int(np.floor((q[k, 0] - origin[0]) / cell))
        j = int(np.floor((q[k, 1] - origin[1]) / cell))
        if i < 0 or j < 0 or i >= n or j >= n:
            continue  # outside the shadow of the mesh: outside
        crossings = 0
        c = i * n + j
        for p in range(start[c], start[c + 1]):
            t = listed[p]
            a, b, d = f[t, 0], f[t, 1], f[t, 2]
            # barycentric coordinates of the ray's foot in the face's shadow
            x0, y0 = v[a, 0] - q[k, 0], v[a, 1] - q[k, 1]
            x1, y1 = v[b, 0] - q[k, 0], v[b, 1] - q[k, 1]
            x2, y2 = v[d, 0] - q[k, 0], v[d, 1] - q[k, 1]
            w0 = x1 * y2 - x2 * y1
            w1 = x2 * y0 - x0 * y2
            w2 = x0 * y1 - x1 * y0
            if not ((w0 >= 0 and w1 >= 0 and w2 >= 0) or (w0 <= 0 and w1 <= 0 and w2 <= 0)):
                continue
            s = w0 + w1 + w2
            if s == 0.0:
                continue  # a face seen edge-on
            z = (w0 * v[a, 2] + w1 * v[b, 2] + w2 * v[d, 2]) / s
            if z > q[k, 2]:
                # +1 where the ray leaves through a face turned along it (an outward face's shadow
                # runs counter-clockwise: s > 0), -1 where it enters through one turned against it
                crossings += 1 if s > 0 else -1
        out[k] = crossings
    return out


def inscribed_ball(points: np.ndarray, normals: np.ndarray, solid: SolidTest,
                   depths: int = 40, stride: int = 10) -> tuple[np.ndarray, float]:
    """A large ball inside the solid: (centre (3,), radius), searched among the samples moved inward
    along their normals (every `stride`-th sample, `depths` depths up to half the samples' extent);
    the radius is the distance to the nearest sample. Raises ValueError when no candidate is inside."""
    p, nrm = np.asarray(points, np.float64), np.asarray(normals, np.float64)
    extent = float((p.max(0) - p.min(0)).max())
    steps = np.linspace(extent / (4 * depths), extent / 2, depths)
    candidates = (p[::stride, None] - steps[None, :, None] * nrm[::stride, None]).reshape(-1, 3)
    candidates = candidates[solid.inside(candidates)]
    if len(candidates) == 0:
        raise ValueError("inscribed_ball: no point moved inward from the samples lies inside the mesh "
                         "(are its faces oriented outward?)")
    distance, _ = cKDTree(p).query(candidates)
    best = int(np.argmax(distance))
    return candidates[best], float(distance[best])


def ball_samples(centre: np.ndarray, radius: float, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """n uniform samples (n, 3) of the sphere of `radius` about `centre`, with their outward normals."""
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return centre + radius * u, u


def largest_piece(points: np.ndarray, spacing: float) -> np.ndarray:
    """(N,) bool: the points of the largest piece, two points within COMPONENT_SPACINGS x `spacing`
    of each other belonging to the same piece."""
    pairs = cKDTree(points).query_pairs(COMPONENT_SPACINGS * spacing, output_type="ndarray")
    n = len(points)
    graph = sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    return label == np.argmax(np.bincount(label))


def cut_to_inside(level_points: np.ndarray, level_normals: np.ndarray, level_solid: SolidTest,
                  points: np.ndarray, normals: np.ndarray, target_solid: SolidTest, centre: np.ndarray,
                  radius: float, area: float, spacing: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Samples of the part of a level's solid inside the target's and within `radius` of `centre`:
    the target's samples (M, 3) inside the level and the ball, the level's samples (M', 3) inside
    the target and the ball, and samples of the ball's sphere inside both (as dense as the target's,
    whose surface `area` is given), the largest piece kept, drawn back to M' points (with normals)."""
    near_p = np.linalg.norm(points - centre, axis=1) < radius
    near_l = np.linalg.norm(level_points - centre, axis=1) < radius
    a = near_p & level_solid.inside(points)
    b = near_l & target_solid.inside(level_points)
    n_sphere = int(min(4 * np.pi * radius**2 / area, 4.0) * len(points))
    sphere_p, sphere_n = ball_samples(centre, radius, n_sphere, rng)
    c = level_solid.inside(sphere_p) & target_solid.inside(sphere_p)
    pts = np.concatenate([points[a], level_points[b], sphere_p[c]])
    nrm = np.concatenate([normals[a], level_normals[b], sphere_n[c]])
    if len(pts) == 0:
        raise ValueError("cut_to_inside: the level, the target and the ball do not overlap")
    keep = largest_piece(pts, spacing)
    pts, nrm = pts[keep], nrm[keep]
    pick = rng.choice(len(pts), len(level_points), replace=len(pts) < len(level_points))
    return pts[pick], nrm[pick]


def voxel_centres(lo: np.ndarray, hi: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """The voxel grid of side h between corners lo and hi (3,): its shape (3,) int and the voxels'
    centres (N, 3), N = the product of the shape, in C order (x slowest)."""
    shape = np.ceil((hi - lo) / h).astype(np.int64) + 1
    grid = np.stack(np.meshgrid(*[lo[i] + h * np.arange(shape[i]) for i in range(3)], indexing="ij"), -1)
    return shape, grid.reshape(-1, 3)


def inside_distance(solid: SolidTest, lo: np.ndarray, hi: np.ndarray, h: float,
                    start: np.ndarray, inside: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Distance inside the solid from `start` (3,): the centres (N, 3) of the voxels of side h
    between corners lo and hi (3,) that lie inside, and their shortest-path lengths (N,) over the
    inside voxels' 26 neighbours (steps h, sqrt(2) h, sqrt(3) h: exact along the axes and
    diagonals, at most about 13% longer than a straight line in other directions), from the voxel nearest `start`; inf where the solid does not connect.
    inside: the solid's test on `voxel_centres(lo, hi, h)` (bool, in its order), when the caller
    has already made it."""
    shape, grid = voxel_centres(lo, hi, h)
    inside = (solid.inside(grid) if inside is None else np.asarray(inside, bool)).reshape(tuple(shape))
    cells = np.argwhere(inside)
    index = np.full(tuple(shape), -1, np.int64)
    index[tuple(cells.T)] = np.arange(len(cells))
    rows, cols, lengths = [], [], []
    for offset in _HALF_OFFSETS:
        other = cells + offset
        ok = ((other >= 0) & (other < shape)).all(1)
        a, b = index[tuple(cells[ok].T)], index[tuple(other[ok].T)]
        rows.append(a[b >= 0])
        cols.append(b[b >= 0])
        lengths.append(np.full(int((b >= 0).sum()), h * np.linalg.norm(offset)))
    n = len(cells)
    graph = sp.coo_matrix((np.concatenate(lengths), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)).tocsr()
    centres = lo + h * cells
    source = int(np.argmin(np.linalg.norm(centres - start, axis=1)))
    return centres, dijkstra(graph, directed=False, indices=source)


def grown_levels(points: np.ndarray, normals: np.ndarray, target_vertices: np.ndarray, faces: np.ndarray,
                 rows: int, n_points: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows (rows, n_points, 3) of points and unit normals, float64: row 0 the ball of
    `inside_out_levels`, row k the part of the target's solid within inside distance r_k of the
    ball's centre, r_k linear from the ball's radius to the farthest sample's distance (the last row
    is the whole target), the largest piece kept. points, normals (M, 3): the target's samples;
    target_vertices (V, 3), faces (F, 3): its closed, outward-oriented mesh."""
    p, nrm = np.asarray(points, np.float64), np.asarray(normals, np.float64)
    solid = SolidTest(target_vertices, faces)
    spacing = median_spacing(p)
    h = VOXEL_SPACINGS * spacing
    rng = np.random.default_rng(seed)
    centre, radius = inscribed_ball(p, nrm, solid)
    voxels, distance = inside_distance(solid, p.min(0) - 2 * h, p.max(0) + 2 * h, h, centre)
    reached = np.isfinite(distance)
    voxels, distance = voxels[reached], distance[reached]
    tree = cKDTree(voxels)
    gap, nearest = tree.query(p)
    sample_distance = distance[nearest] + gap
    # the distance's gradient at each voxel (least squares over its neighbours): the front's normal
    near_gap, near = tree.query(voxels, k=27, distance_upper_bound=1.8 * h)
    valid = np.isfinite(near_gap)
    near = np.where(valid, near, 0)
    dx = np.where(valid[..., None], voxels[near] - voxels[:, None], 0.0)
    dd = np.where(valid, distance[near] - distance[:, None], 0.0)
    gradient = np.linalg.solve(np.einsum("vki,vkj->vij", dx, dx) + 1e-12 * np.eye(3),
                               np.einsum("vki,vk->vi", dx, dd)[..., None])[..., 0]
    gradient /= np.maximum(np.linalg.norm(gradient, axis=1, keepdims=True), 1e-12)
    area = float(face_areas(target_vertices, faces).sum())
    front_share = min(1.0, len(p) / area * h * h)  # one voxel per h^2 of front: as dense as the samples
    first = INSCRIBED_FRACTION * radius
    last = float(sample_distance.max()) * (1 + 1e-6)
    out_p = np.empty((rows, n_points, 3))
    out_n = np.empty((rows, n_points, 3))
    out_p[0], out_n[0] = ball_samples(centre, first, n_points, rng)
    for row in range(1, rows):
        r = first + (last - first) * row / max(rows - 1, 1)
        shell = (np.abs(distance - r) < 0.5 * h) & (rng.random(len(distance)) < front_share)
        front = voxels[shell] - (distance[shell] - r)[:, None] * gradient[shell]
        front_n = gradient[shell]
        kept = solid.inside(front) if len(front) else np.zeros(0, bool)
        within = sample_distance < r
        pts = np.concatenate([p[within], front[kept]])
        nn = np.concatenate([nrm[within], front_n[kept]])
        keep = largest_piece(pts, spacing)
        pick = rng.choice(int(keep.sum()), n_points, replace=int(keep.sum()) < n_points)
        out_p[row], out_n[row] = pts[keep][pick], nn[keep][pick]
    return out_p, out_n


def inside_out_levels(level_points: np.ndarray, level_normals: np.ndarray, level_vertices: np.ndarray,
                      faces: np.ndarray, points: np.ndarray, normals: np.ndarray, target_vertices: np.ndarray,
                      rows: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The first `rows` coarse-to-fine levels cut to the target's inside; the rest unchanged.

    Args:
        level_points, level_normals: (L, M', 3) samples of the levels, the roundest first
            (`scale_space.level_targets`); level_vertices (L, V, 3) the levels' meshes on `faces`
            (F, 3), the same rows.
        points, normals: (M, 3) the target's samples; target_vertices (V, 3) its mesh on `faces`.
        rows: how many levels to cut (0 <= rows <= L); row 0 becomes a ball inside the target.
        seed: the draws' generator seed.

    Returns:
        points and unit normals (L, M', 3) float32.
    """
    L = level_points.shape[0]
    if not 0 <= rows <= L:
        raise ValueError(f"inside_out_levels: rows must lie in [0, {L}], got {rows}")
    out_p = np.array(level_points, np.float64)
    out_n = np.array(level_normals, np.float64)
    if rows == 0:
        return out_p.astype(np.float32), out_n.astype(np.float32)
    p, nrm = np.asarray(points, np.float64), np.asarray(normals, np.float64)
    target_solid = SolidTest(target_vertices, faces)
    spacing = median_spacing(p)
    rng = np.random.default_rng(seed)
    centre, radius = inscribed_ball(p, nrm, target_solid)
    first = INSCRIBED_FRACTION * radius
    out_p[0], out_n[0] = ball_samples(centre, first, out_p.shape[1], rng)
    # the ball grows geometrically until it holds the whole target, after BALL_ROWS_FRACTION of the
    # cut rows: the surface grows out of it a little per level, as it grows a limb out of the flow's stubs
    last = float(np.linalg.norm(p - centre, axis=1).max()) * (1 + 1e-6)
    area = float(face_areas(target_vertices, faces).sum())
    for row in range(1, rows):
        ball = first * (last / first) ** min(row / max(BALL_ROWS_FRACTION * (rows - 1), 1), 1.0)
        out_p[row], out_n[row] = cut_to_inside(out_p[row], out_n[row], SolidTest(level_vertices[row], faces),
                                               p, nrm, target_solid, centre, ball, area, spacing, rng)
    return out_p.astype(np.float32), out_n.astype(np.float32)
