"""A target's coarse-to-fine scale space: conformalized mean-curvature flow (numpy + scipy).

Conformalized mean-curvature flow (cMCF; Kazhdan, Solomon and Ben-Chen, "Can mean-curvature flow
be modified to be non-singular?", SGP 2012) smooths a genus-0 mesh into a round sphere without
the pinching of plain mean-curvature flow: each implicit step solves::

    (M_t + dt * L_0) x_{t+1} = M_t x_t

with L_0 the cotangent stiffness of the *input* mesh (fixed: this is what keeps thin parts from
collapsing into singularities) and M_t the lumped mass of the current one.  Protrusions (legs,
horns, ears) shrink first and the body rounds last, so the flow read backwards grows a shape out
of a sphere.  The DDK's coarse-to-fine schedule (`[ddk] coarse_to_fine`) deforms the template
toward these levels in turn, the roundest first: every level is close to the one before, so the
chamfer's nearest-point pull stays local and the surface does not wrap a protrusion's convex hull
into membranes.

Every level is moved back to the input's area-weighted centroid and scaled to the input's surface
area, so the levels differ in shape, not in position or size.  Vertex count and faces are those of
the input.  Units: the mesh's own.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .surface import face_areas


def cotangent_stiffness(vertices: np.ndarray, faces: np.ndarray) -> sp.csr_matrix:
    """(V, V) cotangent stiffness L (positive semi-definite: x^T L x = the Dirichlet energy):
    L_ij = -(cot a_ij + cot b_ij) / 2 for an edge ij, L_ii = -sum_j L_ij."""
    v, f = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    rows, cols, vals = [], [], []
    for k in range(3):
        i, j, o = f[:, (k + 1) % 3], f[:, (k + 2) % 3], f[:, k]
        a, b = v[i] - v[o], v[j] - v[o]
        cross = np.linalg.norm(np.cross(a, b), axis=1)
        cot = np.einsum("ij,ij->i", a, b) / np.maximum(cross, 1e-300)
        rows += [i, j]
        cols += [j, i]
        vals += [-cot / 2, -cot / 2]
    n = len(v)
    off = sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)).tocsr()
    return (off - sp.diags(np.asarray(off.sum(axis=1)).ravel())).tocsr()


def lumped_mass(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V,) barycentric vertex areas: a third of the area of every incident face."""
    f = np.asarray(faces, np.int64)
    return np.bincount(f.ravel(), weights=np.repeat(face_areas(vertices, f) / 3, 3), minlength=len(vertices))


def _to_unit_area(x: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """x moved to its area-weighted centroid and scaled to unit surface area, with that centroid
    (3,) and the scale (x = centroid + scale * unit)."""
    mass = lumped_mass(x, faces)
    center = (mass[:, None] * x).sum(0) / mass.sum()
    scale = float(np.sqrt(mass.sum()))
    return (x - center) / scale, center, scale


def conformal_flow(vertices: np.ndarray, faces: np.ndarray, steps: int, dt: float, growth: float = 1.0) -> np.ndarray:
    """Levels (steps + 1, V, 3) of cMCF: level 0 the input, level k after k implicit steps.

    Step k (0-based) has time step ``dt * growth**k`` for the mesh scaled to unit surface area (so
    the same dt smooths every input alike): growth > 1 spaces the levels finely near the input,
    where the limbs separate, and coarsely near the sphere.  Each level keeps the input's area and
    area-weighted centroid.
    """
    v0 = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if steps < 0 or dt <= 0 or growth <= 0:
        raise ValueError(f"conformal_flow: steps must be >= 0, dt and growth > 0, got {steps}, {dt}, {growth}")
    area = lumped_mass(v0, f).sum()
    if not np.isfinite(area) or area <= 0:
        raise ValueError("conformal_flow: the mesh has no area")
    x, center, scale = _to_unit_area(v0, f)  # unit area: dt means the same for every input
    stiffness = cotangent_stiffness(x, f)
    levels = [v0]
    for k in range(steps):
        mass = lumped_mass(x, f)
        system = (sp.diags(mass) + dt * growth**k * stiffness).tocsc()
        x, _, _ = _to_unit_area(spla.splu(system).solve(mass[:, None] * x), f)
        levels.append(center + scale * x)
    return np.stack(levels)


def level_targets(vertices: np.ndarray, faces: np.ndarray, n_levels: int, dt: float, n_points: int,
                  seed: int, growth: float = 1.0, flow: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Surface samples of the cMCF levels 1..n_levels of a mesh (`conformal_flow`), the roundest first.
    `flow`: those levels (n_levels + 1, V, 3), when the caller has already computed them.

    Every level is sampled uniformly by its own area (i.i.d., from ``default_rng(seed)``), like a
    target.  Carrying one sample of the input through the levels instead keeps a limb's samples
    on its shrunken stub: the fit is no better (measured on beast and ogre) and the dense clusters
    made the neighbour lists 2.7x slower.

    Returns:
        points (n_levels, n_points, 3) float32 and the normals of their faces (n_levels, n_points,
        3) float32, unit; row 0 is level n_levels, the last row level 1 (the input itself, level
        0, is the caller's target).
    """
    if n_levels < 1 or n_points < 1:
        raise ValueError(f"level_targets: n_levels and n_points must be >= 1, got {n_levels}, {n_points}")
    f = np.asarray(faces, np.int64)
    flow = conformal_flow(vertices, f, n_levels, dt, growth) if flow is None else flow
    if flow.shape[0] != n_levels + 1:
        raise ValueError(f"level_targets: got {flow.shape[0]} flow levels for n_levels = {n_levels}")
    levels = flow[:0:-1]  # levels n_levels .. 1
    rng = np.random.default_rng(seed)
    points, normals = [], []
    for level in levels:
        corners = level[f]  # (F, 3 corners, 3)
        e1, e2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
        cross = np.cross(e1, e2)
        area = 0.5 * np.linalg.norm(cross, axis=1)
        face = rng.choice(len(f), n_points, p=area / area.sum())
        u, w = rng.random(n_points), rng.random(n_points)
        outside = u + w > 1  # reflect into the triangle: uniform on it
        u[outside], w[outside] = 1 - u[outside], 1 - w[outside]
        points.append(corners[face, 0] + u[:, None] * e1[face] + w[:, None] * e2[face])
        normals.append(cross[face] / np.maximum(2 * area[face], 1e-300)[:, None])
    return np.stack(points).astype(np.float32), np.stack(normals).astype(np.float32)
