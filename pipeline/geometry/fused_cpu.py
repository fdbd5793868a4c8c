"""The DDK gradient of one shape in one compiled pass (numba), for the CPU.

The same sums as :mod:`pipeline.geometry.energies` (its ``*_grad`` functions stay the reference,
the GPU path and the tests' oracle), written per vertex over CSR neighbour lists instead of as
a dozen gathers and scatters: on a CPU the torch versions spend most of a mesh step (5k
vertices) dispatching small operations. Arithmetic in float64, result in the input's dtype.

Letters: V vertices, M target points, k potential neighbours; ``nbr_off`` (V+1,) and ``nbr``
(2E,) the one-ring of every vertex (CSR), ``deg`` (V,) its size (at least 1).
"""

from __future__ import annotations

import numba
import numpy as np
import torch

from .energies import AREA_WEIGHT_RATIO
from .topology import MeshTopology


def csr_neighbours(topo: MeshTopology) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One-ring lists of topo as CSR: (offsets (V+1,) int64, neighbours (2E,) int64, degree (V,) float64)."""
    pairs = topo.pairs.cpu().numpy()
    order = np.lexsort((pairs[:, 1], pairs[:, 0]))
    p, k = pairs[order, 0], pairs[order, 1]
    V = topo.n_vertices
    counts = np.bincount(p, minlength=V)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return offsets, np.ascontiguousarray(k, dtype=np.int64), np.maximum(counts, 1).astype(np.float64)


@numba.njit(nogil=True, cache=True)
def _chamfer_potential(x, y, idx_xy, idx_yx, knn, lam_c, lam_p, g):
    """g += lam_c * d chamfer / dx + lam_p * d potential / dx (the sums of energies.chamfer_grad
    and energies.potential_grad)."""
    V = x.shape[0]
    for i in range(V):
        j = idx_xy[i]
        for a in range(3):
            g[i, a] += lam_c * 2.0 * (x[i, a] - y[j, a])
    for j in range(y.shape[0]):
        i = idx_yx[j]
        for a in range(3):
            g[i, a] += lam_c * 2.0 * (x[i, a] - y[j, a])
    if lam_p > 0.0:
        for i in range(V):
            for c in range(knn.shape[1]):
                n = knn[i, c]
                d0 = x[i, 0] - x[n, 0]
                d1 = x[i, 1] - x[n, 1]
                d2 = x[i, 2] - x[n, 2]
                s = 1.0 + d0 * d0 + d1 * d1 + d2 * d2
                f = -2.0 * lam_p / (s * s)
                g[i, 0] += f * d0
                g[i, 1] += f * d1
                g[i, 2] += f * d2
                g[n, 0] -= f * d0
                g[n, 1] -= f * d1
                g[n, 2] -= f * d2


@numba.njit(nogil=True, cache=True, inline="always")
def _ring_sum(x, nbr_off, nbr, p):
    """Sum of x over the one-ring of vertex p: (sx, sy, sz)."""
    sx = 0.0
    sy = 0.0
    sz = 0.0
    for c in range(nbr_off[p], nbr_off[p + 1]):
        k = nbr[c]
        sx += x[k, 0]
        sy += x[k, 1]
        sz += x[k, 2]
    return sx, sy, sz


@numba.njit(nogil=True, cache=True)
def _mesh_terms(x, nbr_off, nbr, deg, delta_ref, normals_at, lam_e, lam_l, lam_n, use_template_lap, g):
    """g += lam_e * d edge / dx + lam_l * d laplacian / dx (template reference) + lam_n * d normal / dx."""
    V = x.shape[0]
    r = np.zeros((V, 3))
    for p in range(V):
        sx, sy, sz = _ring_sum(x, nbr_off, nbr, p)
        n = nbr_off[p + 1] - nbr_off[p]
        # edge: sum over the one-ring of 2 (p - k) = 2 (n p - sum k)
        g[p, 0] += lam_e * 2.0 * (n * x[p, 0] - sx)
        g[p, 1] += lam_e * 2.0 * (n * x[p, 1] - sy)
        g[p, 2] += lam_e * 2.0 * (n * x[p, 2] - sz)
        if use_template_lap:
            r[p, 0] = x[p, 0] - sx / deg[p] - delta_ref[p, 0]
            r[p, 1] = x[p, 1] - sy / deg[p] - delta_ref[p, 1]
            r[p, 2] = x[p, 2] - sz / deg[p] - delta_ref[p, 2]
    if use_template_lap:
        for p in range(V):
            wx = 0.0
            wy = 0.0
            wz = 0.0
            for c in range(nbr_off[p], nbr_off[p + 1]):
                k = nbr[c]
                wx += r[k, 0] / deg[k]
                wy += r[k, 1] / deg[k]
                wz += r[k, 2] / deg[k]
            g[p, 0] += lam_l * 2.0 * (r[p, 0] - wx)
            g[p, 1] += lam_l * 2.0 * (r[p, 1] - wy)
            g[p, 2] += lam_l * 2.0 * (r[p, 2] - wz)
    if lam_n > 0.0:
        for p in range(V):
            for c in range(nbr_off[p], nbr_off[p + 1]):
                k = nbr[c]
                # pair (p, k): s = <p - k, n_p>; 2 s n_p to p and its opposite to k
                s = ((x[p, 0] - x[k, 0]) * normals_at[p, 0] + (x[p, 1] - x[k, 1]) * normals_at[p, 1]
                     + (x[p, 2] - x[k, 2]) * normals_at[p, 2])
                f = lam_n * 2.0 * s
                for a in range(3):
                    g[p, a] += f * normals_at[p, a]
                    g[k, a] -= f * normals_at[p, a]


@numba.njit(nogil=True, cache=True)
def vertex_normals_into(x, faces, out):
    """out (V, 3) = the area-weighted unit vertex normals of x (energies.vertex_normals; a vertex
    whose faces are all degenerate gets 0)."""
    out[:] = 0.0
    for f in range(faces.shape[0]):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        e1x, e1y, e1z = x[b, 0] - x[a, 0], x[b, 1] - x[a, 1], x[b, 2] - x[a, 2]
        e2x, e2y, e2z = x[c, 0] - x[a, 0], x[c, 1] - x[a, 1], x[c, 2] - x[a, 2]
        cx = e1y * e2z - e1z * e2y
        cy = e1z * e2x - e1x * e2z
        cz = e1x * e2y - e1y * e2x
        for v in (a, b, c):
            out[v, 0] += cx
            out[v, 1] += cy
            out[v, 2] += cz
    for v in range(x.shape[0]):
        length = max(np.sqrt(out[v, 0] ** 2 + out[v, 1] ** 2 + out[v, 2] ** 2), 1e-30)
        out[v, 0] /= length
        out[v, 1] /= length
        out[v, 2] /= length


@numba.njit(nogil=True, cache=True)
def _tangential(x, faces, nbr_off, nbr, weight, out):
    """out = the tangential part of the umbrella vector of every vertex, its neighbours' mean weighted
    by `weight` (V,) (energies.tangential_relaxation: all ones for "uniform", the clipped vertex
    areas for "area"; with ones the sums and the mean are exactly the unweighted ones)."""
    V = x.shape[0]
    nrm = np.empty((V, 3))
    vertex_normals_into(x, faces, nrm)
    for p in range(V):
        sx, sy, sz, total = 0.0, 0.0, 0.0, 0.0
        for i in range(nbr_off[p], nbr_off[p + 1]):
            q = nbr[i]
            sx += weight[q] * x[q, 0]
            sy += weight[q] * x[q, 1]
            sz += weight[q] * x[q, 2]
            total += weight[q]
        total = max(total, 1e-300)
        ux = sx / total - x[p, 0]
        uy = sy / total - x[p, 1]
        uz = sz / total - x[p, 2]
        nx, ny, nz = nrm[p, 0], nrm[p, 1], nrm[p, 2]
        dot = ux * nx + uy * ny + uz * nz
        out[p, 0] = ux - dot * nx
        out[p, 1] = uy - dot * ny
        out[p, 2] = uz - dot * nz


@numba.njit(nogil=True, cache=True)
def _clipped_vertex_areas(x, faces, ratio):
    """(V,) a third of the area of the faces around each vertex (energies.vertex_areas), clipped to
    within `ratio` of their median."""
    area = np.zeros(x.shape[0])
    for f in range(faces.shape[0]):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        e1x, e1y, e1z = x[b, 0] - x[a, 0], x[b, 1] - x[a, 1], x[b, 2] - x[a, 2]
        e2x, e2y, e2z = x[c, 0] - x[a, 0], x[c, 1] - x[a, 1], x[c, 2] - x[a, 2]
        cx = e1y * e2z - e1z * e2y
        cy = e1z * e2x - e1x * e2z
        cz = e1x * e2y - e1y * e2x
        third = np.sqrt(cx * cx + cy * cy + cz * cz) / 6.0
        area[a] += third
        area[b] += third
        area[c] += third
    median = np.median(area)
    return np.minimum(np.maximum(area, median / ratio), median * ratio)


class FusedTerms:
    """The compiled per-shape gradient of a DDK configuration on one template topology (or none)."""

    def __init__(self, topo: MeshTopology | None, delta_template: torch.Tensor | None):
        self.topo = topo
        if topo is not None:
            self.nbr_off, self.nbr, self.deg = csr_neighbours(topo)
            self.faces = np.ascontiguousarray(topo.faces.cpu().numpy(), dtype=np.int64)
        self.delta_ref = (np.ascontiguousarray(delta_template[0].double().cpu().numpy())
                          if delta_template is not None else np.zeros((1, 3)))

    def gradient(self, x: np.ndarray, y: np.ndarray, idx_xy: np.ndarray, idx_yx: np.ndarray, knn: np.ndarray | None,
                 normals_at: np.ndarray | None, lam_c: float, lam_p: float, lam_e: float, lam_l: float,
                 lam_n: float, template_laplacian: bool) -> np.ndarray:
        """The un-normalised gradient (V, 3) float64 of one shape: x (V, 3), y (M, 3) float64;
        idx_xy (V,), idx_yx (M,), knn (V, k) int64 (None with lam_p = 0); normals_at (V, 3) the
        target normals at idx_xy (None with lam_n = 0)."""
        g = np.zeros(x.shape)
        _chamfer_potential(x, y, idx_xy, idx_yx, knn if knn is not None else np.zeros((x.shape[0], 0), np.int64),
                           lam_c, lam_p if knn is not None else 0.0, g)
        if self.topo is not None and (lam_e > 0 or lam_n > 0 or (lam_l > 0 and template_laplacian)):
            _mesh_terms(x, self.nbr_off, self.nbr, self.deg, self.delta_ref,
                        normals_at if normals_at is not None else np.zeros((1, 3)), lam_e, lam_l,
                        lam_n if normals_at is not None else 0.0, bool(lam_l > 0 and template_laplacian), g)
        return g

    def tangential(self, x: np.ndarray, weights: str = "uniform", density: np.ndarray | None = None) -> np.ndarray:
        """The tangential relaxation (V, 3) of x (V, 3) float64 (energies.tangential_relaxation;
        "feature": the clipped areas times `density` (V,))."""
        out = np.empty(x.shape)
        weight = (_clipped_vertex_areas(x, self.faces, AREA_WEIGHT_RATIO) if weights in ("area", "feature")
                  else np.ones(x.shape[0]))
        if weights == "feature":
            if density is None:
                raise ValueError("FusedTerms.tangential: weights 'feature' needs the vertex density (V,)")
            weight = weight * density
        _tangential(x, self.faces, self.nbr_off, self.nbr, weight, out)
        return out
