"""Webs between limbs unzipped toward the body (sphere-to-mesh DDK, ``[ddk] unzip_step``).

When two limbs close together grow out of the body (a deer's left and right legs), the strip of
faces that joined their stubs when they first parted is stretched down with them into a web: its
vertices are pulled onto the two limbs' inner walls, level with them, and no term pulls them up
to the crotch (data_specs/README.md, "Why the webs form"). With the connectivity fixed, the web
can only go if those vertices slide up the limbs.

An edge *bridges* a gap when its two ends' nearest target samples turn against each other
(normals more than 90 degrees apart: BRIDGE_DOT) and their midpoint lies in front of the target
surface (on the side its normal points to), farther than `far` sample spacings from it (``[ddk]
unzip_gap``, FAR_SPACINGS by default): its ends sit on two walls of the target with empty space
between them. At 2 spacings the edges across a crease where an arm lies against the body bridge
too, and their vertices, slid up the crease and pulled back by the chamfer every step, fold
(cheburashka 1.35% inverted; 0.17% at 4). (Without the normals' test,
every long edge across a concave corner, where a leg meets the belly, bridges too, and the legs
are drained of vertices; at 120 degrees, as :mod:`.feature_size` counts a gap, the webs stay.) Each step
the ends of every bridging edge slide `length` along their tangent plane toward the body: down the
distance through the target's inside from its deepest point (shortest paths over a voxel grid, as
the grown levels use, :func:`.inside_out.inside_distance`), whose gradient runs along a limb. The
inside is told from the oriented samples alone (a point is inside where it lies behind its nearest
sample's tangent plane), so the kernel needs no target mesh.

Letters: M samples, V vertices, E edges. Units: the samples' own.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .grid_nn import median_spacing
from .inside_out import VOXEL_SPACINGS, inside_distance, voxel_centres
from .surface import vertex_normals

FAR_SPACINGS = 4.0  # a bridging edge's midpoint lies this many sample spacings in front of the target
BRIDGE_DOT = 0.0  # ... and its ends' nearest samples' normals are more than 90 degrees apart
GRADIENT_NEIGHBOURS = 12  # samples in each least-squares fit of the inside distance's gradient
MAX_VOXELS = 500_000  # the voxel side grows beyond VOXEL_SPACINGS sample spacings to stay under this
# transport_hold_webs holds the bridging ends and the vertices within this many edges of them (the
# deer, seed 0: 2.23x the floor with 1, 1.86x with 2)
WEB_RINGS = 2


class SampledSolid:
    """The inside of a closed surface given as oriented samples: a point is inside where it lies
    behind the tangent plane of its nearest sample. points, normals (M, 3), outward."""

    def __init__(self, points: np.ndarray, normals: np.ndarray, tree: cKDTree | None = None):
        self.points = np.asarray(points, np.float64)
        self.normals = np.asarray(normals, np.float64)
        self.tree = tree if tree is not None else cKDTree(self.points)

    def depth(self, q: np.ndarray) -> np.ndarray:
        """(N,) the distance of q (N, 3) to its nearest sample, negative outside."""
        q = np.asarray(q, np.float64)
        distance, nearest = self.tree.query(q)
        behind = np.einsum("ij,ij->i", q - self.points[nearest], self.normals[nearest]) < 0
        return np.where(behind, distance, -distance)

    def inside(self, q: np.ndarray) -> np.ndarray:
        return self.depth(q) > 0


def body_directions(points: np.ndarray, normals: np.ndarray, tree: cKDTree | None = None) -> np.ndarray:
    """(M, 3) unit directions at the samples points (M, 3) (outward unit normals (M, 3)) toward the
    body, in each sample's tangent plane: minus the gradient of the distance through the inside from
    the deepest inside voxel, fitted by least squares over each sample's GRADIENT_NEIGHBOURS nearest
    samples."""
    p = np.asarray(points, np.float64)
    tree = tree if tree is not None else cKDTree(p)
    solid = SampledSolid(p, normals, tree)
    h = VOXEL_SPACINGS * median_spacing(p, tree)
    h = max(h, float(np.prod(p.max(0) - p.min(0) + 4 * h) / MAX_VOXELS) ** (1 / 3))
    lo, hi = p.min(0) - 2 * h, p.max(0) + 2 * h
    _, grid = voxel_centres(lo, hi, h)
    depth = solid.depth(grid)
    if not (depth > 0).any():
        raise ValueError("body_directions: no voxel lies inside the samples (are their normals outward?)")
    voxels, distance = inside_distance(solid, lo, hi, h, grid[int(np.argmax(depth))], inside=depth > 0)
    reached = np.isfinite(distance)
    gap, nearest = cKDTree(voxels[reached]).query(p)
    d = distance[reached][nearest] + gap
    k = min(GRADIENT_NEIGHBOURS + 1, len(p))
    _, near = tree.query(p, k=k)
    dx = p[near[:, 1:]] - p[:, None]
    dd = d[near[:, 1:]] - d[:, None]
    # the neighbours lie on the surface, so the fit is made in each sample's tangent plane: across
    # it the neighbours say nothing, and a 3D fit's normal part is noise
    n = np.asarray(normals, np.float64)
    dx = dx - np.einsum("mki,mi->mk", dx, n)[..., None] * n[:, None]
    scale = np.einsum("mki,mki->m", dx, dx)[:, None, None]
    system = np.einsum("mki,mkj->mij", dx, dx) + scale * np.einsum("mi,mj->mij", n, n)  # the normal part: 0
    gradient = np.linalg.solve(system, np.einsum("mki,mk->mi", dx, dd)[..., None])[..., 0]
    return -gradient / np.maximum(np.linalg.norm(gradient, axis=1, keepdims=True), 1e-300)


def bridging_edges(nearest: np.ndarray, edges: np.ndarray, points: np.ndarray, normals: np.ndarray,
                   tree: cKDTree, spacing: float, far: float = FAR_SPACINGS) -> np.ndarray:
    """(E,) bool: the edges (E, 2) whose ends' nearest samples (nearest (V,) indices into points
    (M, 3), normals (M, 3)) turn against each other (normals' dot under BRIDGE_DOT) and have their midpoint
    in front of the target, farther than `far` x `spacing` from its nearest sample."""
    a, b = nearest[edges[:, 0]], nearest[edges[:, 1]]
    out = np.einsum("ij,ij->i", normals[a], normals[b]) < BRIDGE_DOT
    candidates = np.flatnonzero(out)  # few: only these midpoints are looked up
    mid = 0.5 * (points[a[candidates]] + points[b[candidates]])
    distance, q = tree.query(mid)
    in_front = np.einsum("ij,ij->i", mid - points[q], normals[q]) > 0
    out[candidates] = in_front & (distance > far * spacing)
    return out


def web_vertices(bridging: np.ndarray, edges: np.ndarray, n_vertices: int, rings: int = WEB_RINGS) -> np.ndarray:
    """(V,) bool: the ends of the bridging edges (bridging (E,) bool over edges (E, 2)) and the
    vertices within `rings` edges of them (``[ddk] transport_hold_webs``: the web's stretched faces
    would otherwise ask the transport for vertices, and it would carry them back into the gap)."""
    web = np.zeros(n_vertices, bool)
    web[edges[bridging].ravel()] = True
    for _ in range(rings):
        web[edges[web[edges].any(1)].ravel()] = True
    return web


def unzip_moves(x: np.ndarray, faces: np.ndarray, edges: np.ndarray, bridging: np.ndarray,
                toward_body: np.ndarray, length: float) -> np.ndarray:
    """(V, 3) moves of x (V, 3): every end of a bridging edge (bridging (E,) bool over edges (E, 2))
    moves `length` along the tangential part (vertex normals of `faces`) of its direction
    toward_body (V, 3); the other vertices and ends whose direction is normal to the surface stay."""
    moves = np.zeros_like(np.asarray(x, np.float64))
    ends = np.unique(edges[bridging].ravel())
    if ends.size == 0:
        return moves
    n = vertex_normals(x, faces)[ends]
    t = toward_body[ends] - np.einsum("ij,ij->i", toward_body[ends], n)[:, None] * n
    size = np.linalg.norm(t, axis=1, keepdims=True)
    moves[ends] = np.where(size > 1e-6, length * t / np.maximum(size, 1e-300), 0.0)
    return moves
