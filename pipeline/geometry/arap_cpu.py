"""The ARAP face kernel's local and global steps of one shape, compiled (numba), for the CPU.

The same quantities as :mod:`pipeline.geometry.arap` (which stays the reference, the GPU path
and the tests' oracle), written per vertex over CSR one-rings: on a CPU the torch versions of a
face step (6,706 vertices) spend most of their time dispatching small operations and in the
batched 3x3 SVD (`python -m bench mesh`, face row).

Rotations without an SVD: the kernel's one-ring rotations change little from one step to the
next, so each is refined from the previous step's by Newton's method on SO(3). R_p maximises
``f(R) = tr(R^T A_p)``, ``A_p = sum_k (x_p - x_k)(t_p - t_k)^T``; with ``R' = exp([w]) R`` and
``B = A R^T``, ``f = f(R) + g.w - w^T H w / 2 + O(|w|^3)`` for ``g = (B32 - B23, B13 - B31,
B21 - B12)`` and ``H = tr(B) I - (B + B^T) / 2``. At the maximum H has the eigenvalues
``s_i + s_j`` of the singular values, so it is positive definite but where two of them vanish
(a one-ring collapsed onto a line). Newton's step ``w = H^-1 g`` is taken only where H is
safely positive definite (then it is near the maximum, not at a saddle) and the step is under
``MAX_NEWTON_ANGLE``; iterated until the step is under ``ROTATION_TOL`` radians (from the last
step's rotations, 1 to 3 iterations). Anywhere else, or after ``ROTATION_MAX_ITERATIONS``, that
vertex takes the exact 3x3 SVD with its reflection fixed, as :func:`.arap.one_ring_rotations`.

Arithmetic in float64. Letters: V vertices; ``nbr_off`` (V+1,), ``nbr`` (2E,) the one-rings
(:func:`.fused_cpu.csr_neighbours`).
"""

from __future__ import annotations

import numba
import numpy as np

from .arap import CG_ITERATIONS, CG_RTOL
from .fused_cpu import _ring_sum, csr_neighbours, vertex_normals_into
from .topology import MeshTopology

ROTATION_TOL = 1e-10  # radians: far below float32 rounding of the coordinates
ROTATION_MAX_ITERATIONS = 8  # then an exact 3x3 SVD (a far or degenerate start)
MAX_NEWTON_ANGLE = 0.5  # radians: a farther step goes to the SVD instead


@numba.njit(nogil=True, cache=True)
def _rotations(x, t, nbr_off, nbr, rotations, tol, max_iterations):
    """Refine rotations (V, 3, 3) in place to the one-ring rotations of x against t; returns the
    most Newton iterations a converged vertex took and how many vertices took the SVD instead."""
    V = x.shape[0]
    most = 0
    fallbacks = 0
    a = np.empty((3, 3))
    b = np.empty((3, 3))
    r = np.empty((3, 3))
    for p in range(V):
        for i in range(3):
            for j in range(3):
                a[i, j] = 0.0
        for c in range(nbr_off[p], nbr_off[p + 1]):
            k = nbr[c]
            for i in range(3):
                ex = x[p, i] - x[k, i]
                for j in range(3):
                    a[i, j] += ex * (t[p, j] - t[k, j])
        for i in range(3):
            for j in range(3):
                r[i, j] = rotations[p, i, j]
        converged = False
        for it in range(max_iterations):
            # B = A R^T
            for i in range(3):
                for j in range(3):
                    b[i, j] = a[i, 0] * r[j, 0] + a[i, 1] * r[j, 1] + a[i, 2] * r[j, 2]
            g0 = b[2, 1] - b[1, 2]
            g1 = b[0, 2] - b[2, 0]
            g2 = b[1, 0] - b[0, 1]
            tr = b[0, 0] + b[1, 1] + b[2, 2]
            h00 = tr - b[0, 0]
            h11 = tr - b[1, 1]
            h22 = tr - b[2, 2]
            h01 = -0.5 * (b[0, 1] + b[1, 0])
            h02 = -0.5 * (b[0, 2] + b[2, 0])
            h12 = -0.5 * (b[1, 2] + b[2, 1])
            c00 = h11 * h22 - h12 * h12
            c01 = h02 * h12 - h01 * h22
            c02 = h01 * h12 - h02 * h11
            det = h00 * c00 + h01 * c01 + h02 * c02
            scale = abs(tr) + 1e-300
            # Newton only where H is safely positive definite (Sylvester): near the maximum
            if not (h00 > 0.0 and h00 * h11 - h01 * h01 > 0.0 and det > 1e-9 * scale * scale * scale):
                break
            c11 = h00 * h22 - h02 * h02
            c12 = h01 * h02 - h00 * h12
            c22 = h00 * h11 - h01 * h01
            w0 = (c00 * g0 + c01 * g1 + c02 * g2) / det
            w1 = (c01 * g0 + c11 * g1 + c12 * g2) / det
            w2 = (c02 * g0 + c12 * g1 + c22 * g2) / det
            angle = np.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
            if angle < tol:
                converged = True
                if it > most:
                    most = it
                break
            if angle > MAX_NEWTON_ANGLE:  # too far for the quadratic model: the SVD below
                break
            # R <- exp([w]) R (Rodrigues)
            ux, uy, uz = w0 / angle, w1 / angle, w2 / angle
            s = np.sin(angle)
            cc = 1.0 - np.cos(angle)
            e00 = 1.0 - cc * (uy * uy + uz * uz)
            e11 = 1.0 - cc * (ux * ux + uz * uz)
            e22 = 1.0 - cc * (ux * ux + uy * uy)
            e01 = cc * ux * uy - s * uz
            e10 = cc * ux * uy + s * uz
            e02 = cc * ux * uz + s * uy
            e20 = cc * ux * uz - s * uy
            e12 = cc * uy * uz - s * ux
            e21 = cc * uy * uz + s * ux
            for j in range(3):
                r0, r1, r2 = r[0, j], r[1, j], r[2, j]
                r[0, j] = e00 * r0 + e01 * r1 + e02 * r2
                r[1, j] = e10 * r0 + e11 * r1 + e12 * r2
                r[2, j] = e20 * r0 + e21 * r1 + e22 * r2
        if not converged:
            # far from the last rotation, near a degenerate one-ring, or slow: the exact answer
            fallbacks += 1
            u, _, vh = np.linalg.svd(a)
            r[:, :] = u @ vh
            if np.linalg.det(r) < 0.0:
                for i in range(3):
                    u[i, 2] = -u[i, 2]
                r[:, :] = u @ vh
        for i in range(3):
            for j in range(3):
                rotations[p, i, j] = r[i, j]
    return most, fallbacks


@numba.njit(nogil=True, cache=True)
def _rhs(t, nbr_off, nbr, rotations, out):
    """out_p = sum_{k in N(p)} (R_p + R_k)(t_p - t_k) / 2 (arap.arap_rhs)."""
    out[:] = 0.0
    for p in range(t.shape[0]):
        for c in range(nbr_off[p], nbr_off[p + 1]):
            k = nbr[c]
            d0 = t[p, 0] - t[k, 0]
            d1 = t[p, 1] - t[k, 1]
            d2 = t[p, 2] - t[k, 2]
            for i in range(3):
                out[p, i] += 0.5 * ((rotations[p, i, 0] + rotations[k, i, 0]) * d0
                                    + (rotations[p, i, 1] + rotations[k, i, 1]) * d1
                                    + (rotations[p, i, 2] + rotations[k, i, 2]) * d2)


@numba.njit(nogil=True, cache=True)
def _apply(diag, lam, nbr_off, nbr, v, out):
    """out = (diag - lam A) v: the screened Laplacian (diag = w + lam deg) on every coordinate."""
    for p in range(v.shape[0]):
        s0, s1, s2 = _ring_sum(v, nbr_off, nbr, p)
        out[p, 0] = diag[p] * v[p, 0] - lam * s0
        out[p, 1] = diag[p] * v[p, 1] - lam * s1
        out[p, 2] = diag[p] * v[p, 2] - lam * s2


@numba.njit(nogil=True, cache=True)
def _solve(w, lam, deg, nbr_off, nbr, rhs, x, iters, rtol):
    """(diag(w) + lam L) x = rhs by Jacobi-preconditioned CG from x (updated in place), one CG per
    coordinate, stopped when all three are below rtol (arap.solve_screened_laplacian's rule);
    returns the iterations taken."""
    V = x.shape[0]
    diag = w + lam * deg
    ap = np.empty((V, 3))
    _apply(diag, lam, nbr_off, nbr, x, ap)
    r = rhs - ap
    z = np.empty((V, 3))
    for p in range(V):
        for a in range(3):
            z[p, a] = r[p, a] / diag[p]
    pdir = z.copy()
    rz = np.zeros(3)
    stop = np.zeros(3)
    for p in range(V):
        for a in range(3):
            rz[a] += r[p, a] * z[p, a]
            stop[a] += rhs[p, a] * rhs[p, a] / diag[p]
    for a in range(3):
        stop[a] = rtol * rtol * max(stop[a], 1e-30)
    for it in range(iters):
        if rz[0] <= stop[0] and rz[1] <= stop[1] and rz[2] <= stop[2]:
            return it
        _apply(diag, lam, nbr_off, nbr, pdir, ap)
        alpha = np.zeros(3)
        for p in range(V):
            for a in range(3):
                alpha[a] += pdir[p, a] * ap[p, a]
        for a in range(3):
            alpha[a] = rz[a] / max(alpha[a], 1e-30)
        rz_new = np.zeros(3)
        for p in range(V):
            for a in range(3):
                x[p, a] += alpha[a] * pdir[p, a]
                r[p, a] -= alpha[a] * ap[p, a]
                z[p, a] = r[p, a] / diag[p]
                rz_new[a] += r[p, a] * z[p, a]
        for a in range(3):
            beta = rz_new[a] / max(rz[a], 1e-30)
            rz[a] = rz_new[a]
            for p in range(V):
                pdir[p, a] = z[p, a] + beta * pdir[p, a]
    return iters


@numba.njit(nogil=True, cache=True)
def _chamfer_anchors(x, y, normals, use_normals, idx_xy, idx_yx, point_to_plane, reverse_weight, q, w):
    """q, w = arap.chamfer_anchors for one shape (see there)."""
    V = x.shape[0]
    for p in range(V):
        j = idx_xy[p]
        d0, d1, d2 = x[p, 0] - y[j, 0], x[p, 1] - y[j, 1], x[p, 2] - y[j, 2]
        if use_normals:
            n0, n1, n2 = normals[j, 0], normals[j, 1], normals[j, 2]
            along = point_to_plane * (d0 * n0 + d1 * n1 + d2 * n2)
            keep = 1.0 - point_to_plane
            d0, d1, d2 = along * n0 + keep * d0, along * n1 + keep * d1, along * n2 + keep * d2
        q[p, 0] = x[p, 0] - d0
        q[p, 1] = x[p, 1] - d1
        q[p, 2] = x[p, 2] - d2
        w[p] = 1.0
    for j in range(y.shape[0]):
        p = idx_yx[j]
        w[p] += reverse_weight
        q[p, 0] += reverse_weight * y[j, 0]
        q[p, 1] += reverse_weight * y[j, 1]
        q[p, 2] += reverse_weight * y[j, 2]
    for p in range(V):
        q[p, 0] /= w[p]
        q[p, 1] /= w[p]
        q[p, 2] /= w[p]


class CompiledArap:
    """The compiled rotations, right-hand side and solve of one template (float64 numpy arrays)."""

    def __init__(self, topo: MeshTopology, template: np.ndarray):
        self.nbr_off, self.nbr, self.deg = csr_neighbours(topo)  # degree at least 1, as topo.degree
        self.template = np.ascontiguousarray(template, dtype=np.float64)
        self.faces = np.ascontiguousarray(topo.faces.cpu().numpy(), dtype=np.int64)

    def vertex_normals(self, x: np.ndarray) -> np.ndarray:
        """(V, 3) area-weighted unit normals of x (V, 3) (energies.vertex_normals)."""
        out = np.empty_like(self.template)
        vertex_normals_into(np.ascontiguousarray(x, dtype=np.float64), self.faces, out)
        return out

    def chamfer_anchors(self, x: np.ndarray, points: np.ndarray, normals: np.ndarray | None, idx_xy: np.ndarray,
                        idx_yx: np.ndarray, point_to_plane: float, reverse_weight: float) -> tuple[np.ndarray, np.ndarray]:
        """arap.chamfer_anchors of one shape: x (V, 3), points and normals (M, 3), idx_xy (V,),
        idx_yx (M,) -> q (V, 3), w (V,)."""
        q, w = np.empty_like(self.template), np.empty(len(self.template))
        use_normals = normals is not None and point_to_plane > 0
        _chamfer_anchors(x, points, normals if use_normals else points, use_normals, idx_xy, idx_yx,
                         float(point_to_plane), float(reverse_weight), q, w)
        return q, w

    def identity_rotations(self) -> np.ndarray:
        """(V, 3, 3) identities: the rotations of the template itself, where a run starts."""
        return np.tile(np.eye(3), (len(self.template), 1, 1))

    def refine_rotations(self, x: np.ndarray, rotations: np.ndarray,
                         reference: np.ndarray | None = None) -> tuple[int, int]:
        """Overwrite rotations (V, 3, 3) with the one-ring rotations of x (V, 3) against the
        reference shape (V, 3; default the template), refined from them; returns the most Newton
        iterations a vertex took and how many vertices fell back to an SVD."""
        return _rotations(np.ascontiguousarray(x, dtype=np.float64), self._reference(reference), self.nbr_off,
                          self.nbr, rotations, ROTATION_TOL, ROTATION_MAX_ITERATIONS)

    def rhs(self, rotations: np.ndarray, reference: np.ndarray | None = None) -> np.ndarray:
        """b (V, 3) of arap.arap_rhs for rotations (V, 3, 3) of the reference (default the template)."""
        out = np.empty_like(self.template)
        _rhs(self._reference(reference), self.nbr_off, self.nbr, rotations, out)
        return out

    def _reference(self, reference: np.ndarray | None) -> np.ndarray:
        if reference is None:
            return self.template
        if reference.shape != self.template.shape:
            raise ValueError(f"ARAP: the reference shape must be {self.template.shape}, got {reference.shape}")
        return np.ascontiguousarray(reference, dtype=np.float64)

    def solve(self, w: np.ndarray, lam: float, rhs: np.ndarray, x0: np.ndarray, iters: int = CG_ITERATIONS,
              rtol: float = CG_RTOL) -> np.ndarray:
        """x (V, 3) solving (diag(w) + lam L) x = rhs from x0 (arap.solve_screened_laplacian)."""
        x = np.array(x0, dtype=np.float64, order="C")
        _solve(np.ascontiguousarray(w, dtype=np.float64), float(lam), self.deg, self.nbr_off, self.nbr,
               np.ascontiguousarray(rhs, dtype=np.float64), x, iters, rtol)
        return x
