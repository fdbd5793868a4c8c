"""Global vertex transport over a mesh: vertices flow along the surface toward where they are too
sparse (sphere-to-mesh DDK, ``[ddk] transport_every``).

A limb that grows out of the body needs vertices, and with a fixed connectivity they can only come
through its root. The tangential relaxation moves each vertex toward its neighbours' weighted
mean, a diffusion: it carries vertices over n edges in about n^2 steps, so a growing leg 30 edges
long is left short of them. On `bench.thin_parts`' deer under `mesh_shared_thin.toml` the legs
(y < -0.2) hold 35% of the target's area and 9% of the mesh's vertices, end in points short of the
hooves, and the fit misses 2x the sampling floor (data_specs/README.md, "Sphere to mesh, vertices
carried into the limbs").

Here the whole mesh moves at once, as density-equalizing maps do (Gastner and Newman 2004): each
vertex's need is its area (a third of its faces') times the density asked for there, over the
mean, less 1 (positive where vertices are too sparse). A potential phi solves L phi = need over
the mesh's graph Laplacian L (factorised once: the connectivity is fixed), and each vertex moves
along the tangential part of phi's gradient, uphill toward the sparse parts, so the flux through a
narrow root is set by everything beyond it. The moves are scaled so that the 99th percentile of
|move| / (the vertex's mean edge length) is ``step`` (less where the mesh is near the density asked
for: FLUX_FLOOR), and capped at ``step`` edge lengths.
Letters: V vertices, E edges, F faces. Units: the vertices' own.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from .surface import face_areas, vertex_normals

# L + REGULARISATION * I: L is singular (the constants), the need sums to zero, so this only fixes
# phi's constant
REGULARISATION = 1e-6
SCALE_QUANTILE = 0.99  # the moves are scaled by this quantile of |gradient| / edge length
# ... or by this many units of need per edge hop (|gradient| x edge length) where that quantile is
# smaller: a mesh near its density moves little, instead of its rounding noise scaled to full steps
# (a limb's root carries tens of units per hop while it grows)
FLUX_FLOOR = 1.0


class VertexTransport:
    """The transport moves of one mesh connectivity: edges (E, 2) int (i < j), faces (F, 3) int."""

    def __init__(self, edges: np.ndarray, faces: np.ndarray, n_vertices: int):
        self.edges = np.asarray(edges, np.int64)
        self.faces = np.asarray(faces, np.int64)
        self.n_vertices = int(n_vertices)
        i, j = self.edges[:, 0], self.edges[:, 1]
        adjacency = sp.coo_matrix((np.ones(len(i)), (i, j)), shape=(n_vertices, n_vertices))
        adjacency = (adjacency + adjacency.T).tocsr()
        self._degree = np.asarray(adjacency.sum(1)).ravel()  # (V,) edges at each vertex
        laplacian = sp.diags(self._degree) - adjacency
        self._solve = splu((laplacian + REGULARISATION * sp.eye(n_vertices)).tocsc()).solve

    def need(self, x: np.ndarray, density: np.ndarray | None = None, held: np.ndarray | None = None) -> np.ndarray:
        """(V,) each vertex's area times `density` (V,) (1 when None) over the mean, less 1, then
        times 1 - held (V,) in [0, 1] (a held vertex neither asks for vertices nor gives them), less
        its mean: positive where the vertices of x (V, 3) are too sparse."""
        area = np.bincount(self.faces.ravel(), np.repeat(face_areas(x, self.faces) / 3.0, 3), minlength=self.n_vertices)
        weighted = area if density is None else area * np.asarray(density, np.float64)
        need = weighted / weighted.mean() - 1.0
        if held is not None:
            need = need * (1.0 - np.asarray(held, np.float64))
        return need - need.mean()

    def moves(self, x: np.ndarray, step: float, density: np.ndarray | None = None,
              held: np.ndarray | None = None) -> np.ndarray:
        """(V, 3) the transport moves of x (V, 3) float64: along the tangent plane, up the gradient of
        phi (L phi = `need`), the 99th percentile of |move| / edge length `step`, none above it."""
        x = np.asarray(x, np.float64)
        phi = self._solve(self.need(x, density, held))
        i, j = self.edges[:, 0], self.edges[:, 1]
        dx = x[j] - x[i]
        dphi = phi[j] - phi[i]
        length2 = np.einsum("ij,ij->i", dx, dx)
        V = self.n_vertices
        # least squares over each vertex's edges: g = sum dphi dx / sum |dx|^2 (per vertex, both ends)
        weighted = dphi[:, None] * dx
        gradient = np.stack([np.bincount(i, weighted[:, k], V) + np.bincount(j, weighted[:, k], V) for k in range(3)], 1)
        gradient /= np.maximum(np.bincount(i, length2, V) + np.bincount(j, length2, V), 1e-300)[:, None]
        normals = vertex_normals(x, self.faces)
        gradient -= np.einsum("ij,ij->i", gradient, normals)[:, None] * normals
        length = np.sqrt(length2)
        edge = (np.bincount(i, length, V) + np.bincount(j, length, V)) / np.maximum(self._degree, 1)
        size = np.linalg.norm(gradient, axis=1)
        scale = max(float(np.quantile(size / np.maximum(edge, 1e-300), SCALE_QUANTILE)),
                    FLUX_FLOOR / max(float(np.median(edge)), 1e-300) ** 2)
        moves = (step / scale) * gradient
        cap = step * edge
        moved = np.linalg.norm(moves, axis=1)
        return moves * np.minimum(1.0, cap / np.maximum(moved, 1e-300))[:, None]

