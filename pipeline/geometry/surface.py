"""Surface maths on triangle meshes in numpy: seeded area-weighted sampling (Monte-Carlo and
Poisson-disk by weighted sample elimination), vertex normals, face areas.

Arrays in, arrays out; no file I/O (that is `pipeline.io.meshes`).  Sampling draws from
``numpy.random.default_rng(seed)``, not pymeshlab, whose sampling filters cannot be seeded.
Units: the mesh's own; areas in those units squared.
"""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from data_specs.spec import SAMPLINGS as SAMPLING_METHODS


# Poisson-disk by weighted sample elimination (Yuksel 2015, "Sample Elimination for
# Generating Poisson Disk Sample Sets"): candidate pool size and the paper's constants.
_POISSON_POOL_FACTOR = 4
_POISSON_ALPHA = 8.0
_POISSON_BETA = 0.65
_POISSON_GAMMA = 1.5
_POISSON_ROUND_FRACTION = 0.05


def sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int, seed: int,
                   method: str = "montecarlo") -> tuple[np.ndarray, np.ndarray]:
    """Sample exactly ``n`` points on a mesh surface, with the normals of their faces.

    Sampling is done in numpy from ``numpy.random.default_rng(seed)`` rather than with
    pymeshlab, whose sampling filters cannot be seeded.

    Args:
        vertices: (V, 3) float; faces: (F, 3) int, outward-oriented for outward normals.
        n: number of points (>= 1).
        seed: non-negative integer; same inputs and seed give bit-identical outputs.
        method: ``"montecarlo"`` (i.i.d. area-weighted, uniform on the surface) or
            ``"poisson"`` (blue noise: weighted sample elimination from a pool of
            4n Monte-Carlo candidates down to exactly n).

    Returns:
        points (n, 3) float32 on the surface and normals (n, 3) float32 of unit length.
    """
    if method not in SAMPLING_METHODS:
        raise ValueError(f"unknown sampling method {method!r}; expected one of {', '.join(SAMPLING_METHODS)}")
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    rng = np.random.default_rng(seed)
    if method == "montecarlo":
        points, normals = _sample_montecarlo(vertices, faces, n, rng)
    else:
        pool_points, pool_normals = _sample_montecarlo(vertices, faces, _POISSON_POOL_FACTOR * n, rng)
        keep = _sample_elimination(pool_points, n, float(face_areas(vertices, faces).sum()))
        points, normals = pool_points[keep], pool_normals[keep]
    return points.astype(np.float32), normals.astype(np.float32)


def _sample_montecarlo(vertices: np.ndarray, faces: np.ndarray, n: int,
                       rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """n area-weighted i.i.d. surface points (n, 3) and unit face normals (n, 3), float64."""
    tri = vertices[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    double_area = np.linalg.norm(cross, axis=1)
    cdf = np.cumsum(double_area)
    if not cdf[-1] > 0:
        raise ValueError("cannot sample a surface with zero total area")
    # side="right" never lands on a zero-area face (its cdf interval is empty)
    face_index = np.searchsorted(cdf, rng.random(n) * cdf[-1], side="right")
    face_index = np.minimum(face_index, len(faces) - 1)
    r1 = np.sqrt(rng.random(n))[:, None]
    r2 = rng.random(n)[:, None]
    a, b, c = tri[face_index, 0], tri[face_index, 1], tri[face_index, 2]
    points = (1.0 - r1) * a + r1 * (1.0 - r2) * b + r1 * r2 * c
    normals = cross[face_index] / double_area[face_index, None]
    return points, normals


def _sample_elimination(points: np.ndarray, n: int, area: float) -> np.ndarray:
    """Indices (n,) of a Poisson-disk subset of ``points`` (M, 3), M >= n, on a surface of this area.

    Each point's weight sums (1 - d / 2r_max)^alpha over its alive neighbours closer than
    2r_max, and the heaviest points are eliminated until n remain.  Yuksel removes one point
    at a time; here each round removes, heaviest first, at most 5% of the alive points among
    those heavier than all their alive neighbours (so no two neighbours go in the same
    round).  That is vectorised, ~30 rounds instead of 3n heap updates, with the same
    nearest-neighbour distance distribution in our measurements.
    """
    m = len(points)
    if m <= n:
        return np.arange(m)
    r_max = np.sqrt(area / (2.0 * np.sqrt(3.0) * n))
    r_min = r_max * (1.0 - (n / m) ** _POISSON_GAMMA) * _POISSON_BETA
    pairs = cKDTree(points).query_pairs(2.0 * r_max, output_type="ndarray")
    first, second = pairs[:, 0], pairs[:, 1]
    distance = np.linalg.norm(points[first] - points[second], axis=1)
    pair_weight = (1.0 - np.maximum(distance, r_min) / (2.0 * r_max)) ** _POISSON_ALPHA
    alive = np.ones(m, dtype=bool)
    n_alive = m
    while n_alive > n:
        live = alive[first] & alive[second]
        first, second, pair_weight = first[live], second[live], pair_weight[live]
        weight = np.bincount(first, pair_weight, m) + np.bincount(second, pair_weight, m)
        # a pair's loser has the lower weight (ties: the higher index); losers are not local maxima
        first_wins = (weight[first] > weight[second]) | ((weight[first] == weight[second]) & (first < second))
        loser = np.zeros(m, dtype=bool)
        loser[np.where(first_wins, second, first)] = True
        candidates = np.flatnonzero(alive & ~loser & (weight > 0))
        if len(candidates) == 0:  # no alive point has a neighbour left: drop the surplus by index
            candidates = np.flatnonzero(alive)
        cap = min(n_alive - n, max(1, int(np.ceil(_POISSON_ROUND_FRACTION * n_alive))))
        if len(candidates) > cap:
            candidates = candidates[np.argsort(-weight[candidates], kind="stable")[:cap]]
        alive[candidates] = False
        n_alive -= len(candidates)
    return np.flatnonzero(alive)


# ----------------------------------------------------------------------------- queries


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (V, 3) float64; zero rows for unreferenced vertices."""
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    # the unnormalised cross product has length 2 * area: summing it is area weighting
    cross = trimesh.triangles.cross(vertices[faces])
    summed = np.zeros_like(vertices)
    for corner in range(3):
        np.add.at(summed, faces[:, corner], cross)
    length = np.linalg.norm(summed, axis=1, keepdims=True)
    return np.divide(summed, length, out=np.zeros_like(summed), where=length > 0)


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) triangle areas, float64."""
    tri = np.asarray(vertices, dtype=np.float64)[faces]
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


def point_chamfer(a: np.ndarray, b: np.ndarray, b_tree: cKDTree | None = None) -> float:
    """Mean-reduced chamfer of point sets a (N, 3) and b (M, 3): mean squared distance to the
    nearest point of the other set, both directions summed (squared length units). b_tree: a
    KD-tree over b, when the caller scores many a against one b."""
    d_ab, _ = (b_tree if b_tree is not None else cKDTree(b)).query(a)
    d_ba, _ = cKDTree(a).query(b)
    return float((d_ab**2).mean() + (d_ba**2).mean())
