"""Local feature size of a target from its oriented samples: how thin it is, or how narrow the gap
beside it (sphere-to-mesh DDK, ``[ddk] tangential_weights = "feature"``).

A 5k-vertex sphere spreads its vertices evenly (or by area) over the target, so a leg 0.11 across
gets about seven edges around it and the gap between two legs, narrower than one edge, gets none:
the mesh cannot part the legs, and the patch that spans the gap stays as a web. Isotropic
remeshers answer this with a sizing field (adaptive remeshing, Dunyach et al. 2013): edges shorter where the surface
is thin or near another part of itself.

Here the feature size at a sample is the distance to the nearest other sample whose normal faces
against its own (normals more than FACING_DOT apart: the other side of a leg, or the leg across a
gap), capped at ``cap``. Tangential relaxation weighted by vertex area times (cap / size)^2 then
evens out area / size^2, so the vertex spacing follows the size, within the density ratio
allowed (`density_factors`). The kernel asks for that density in full where a vertex lies on the
target and fades it out away from it (`faded_off_target`), and lowers the ratio to 1 over the
first part of the run (`DDKConfig.feature_ratio`): the legs part early, the detail gets its
vertices back at the end. Letters: M samples, V vertices, k neighbours. Units: the samples' own.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

FACING_DOT = -0.5  # normals at more than 120 degrees face against each other
NEIGHBOURS = 256  # nearest samples searched for a facing one (a leg's far side lies within them)


def feature_size(points: np.ndarray, normals: np.ndarray, cap: float, tree: cKDTree | None = None,
                 neighbours: int = NEIGHBOURS) -> np.ndarray:
    """(M,) the distance from each sample of points (M, 3), unit normals (M, 3), to the nearest sample
    whose normal faces against its own (dot below FACING_DOT), or `cap` where none lies nearer."""
    points = np.asarray(points, np.float64)
    normals = np.asarray(normals, np.float64)
    tree = tree if tree is not None else cKDTree(points)
    k = min(neighbours, len(points))
    dist, idx = tree.query(points, k=k, distance_upper_bound=cap)
    dist, idx = dist.reshape(len(points), k), idx.reshape(len(points), k)
    found = idx < len(points)  # beyond the cap the tree reports index M
    dots = np.einsum("mj,mkj->mk", normals, normals[np.where(found, idx, 0)])
    facing = found & (dots < FACING_DOT)
    return np.where(facing, dist, np.inf).min(axis=1).clip(max=cap)


def density_factors(size: np.ndarray, cap: float, ratio: float) -> np.ndarray:
    """(M,) (cap / size)^2 with size clipped to [cap / sqrt(ratio), cap]: 1 where the target is at
    least `cap` thick, up to `ratio` where it is thinnest. The relaxation's vertex density there."""
    lo = cap / np.sqrt(ratio)
    return (cap / np.clip(size, lo, cap)) ** 2


def faded_off_target(factors: np.ndarray, distance: np.ndarray, reach: float) -> np.ndarray:
    """(V,) 1 + (factors - 1) (1 - distance / reach), clipped to [0, 1] in the fade: the density
    `factors` (V,) asked for at vertices `distance` (V,) from the target, in full on it, none
    (1) from `reach` on."""
    return 1.0 + np.clip(1.0 - np.asarray(distance) / reach, 0.0, 1.0) * (np.asarray(factors) - 1.0)
