"""The chamfer's forward half on points sampled over the mesh faces (sphere-to-mesh DDK,
``[ddk] lambda_s``).

The kernel's chamfer pulls each *vertex* to its nearest target point. A web between two legs has
its vertices on the legs, near target points, and its faces in the air between them: the vertex
term barely sees it. PyTorch3D's mesh fitting, which the paper builds on, measures the chamfer on
points sampled uniformly over the faces instead, and so sees every face's area.

Each step draws ``surface_samples`` x V points over the current mesh, each face chosen in
proportion to its area and the point uniform in it (barycentric coordinates), and pulls each
point toward its nearest target point by 2 (p - q). A vertex moves by the mean pull of the samples
in its faces (weighted by their barycentric coordinate of it), times its vertex area over the
median vertex area, clipped at SURFACE_AREA_CLIP. Unclipped, that is in expectation the gradient
of V times the area-mean squared distance of the surface to the target, so big (stretched) faces
pull hardest; clipped, the step stays stable where one vertex holds many times the median area
(a thin leg's long faces made the unclipped sum diverge on the deer).

With ``surface_quadrature = "centroids"`` the points are the faces' centroids instead, one per
face, each pull weighted by its face's area (`centroid_pull`): the same mean in expectation to
first order, without the sampling noise, which grows with the distance to the target. Letters: V
vertices, F faces, n samples. Units: the mesh's own.
"""

from __future__ import annotations

import numpy as np
import torch

from .surface import face_areas

SURFACE_AREA_CLIP = 16.0  # the most a vertex's pull is scaled by its area over the median (4 held beast's web)


def sample_faces(x: np.ndarray, faces: np.ndarray, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """n points uniform over the surface of (x (V, 3), faces (F, 3)): their faces (n,) int64,
    each chosen in proportion to its area, and barycentric coordinates (n, 3), uniform in it."""
    cdf = np.cumsum(face_areas(x, faces))
    face = np.minimum(np.searchsorted(cdf, rng.random(n) * cdf[-1], side="right"), len(faces) - 1)
    r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
    bary = np.stack([1.0 - r1, r1 * (1.0 - r2), r1 * r2], axis=1)
    return face.astype(np.int64), bary


def sample_points(x: torch.Tensor, faces: torch.Tensor, face: torch.Tensor, bary: torch.Tensor) -> torch.Tensor:
    """(n, 3) the points at barycentric coordinates bary (n, 3) of faces[face] (n,) of x (V, 3)."""
    return (bary.unsqueeze(-1) * x[faces[face]]).sum(1)


def vertex_areas(x: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """(V,) a third of the area of every face around each vertex of x (V, 3). The same quantity as
    `energies.vertex_areas`, summed in another order: the measured `lambda_s` runs
    (data_specs/README.md) were made with this one, and the other changes them by float rounding
    (beast, seed 0: 0.79% inverted against 0.92%; the 4000-step runs are chaotic)."""
    a, b, c = x[faces[:, 0]], x[faces[:, 1]], x[faces[:, 2]]
    third = torch.linalg.cross(b - a, c - a).norm(dim=-1, keepdim=True) / 6.0  # (F, 1)
    area = torch.zeros((x.shape[0], 1), dtype=x.dtype, device=x.device)
    return area.index_add_(0, faces.reshape(-1), third.repeat_interleave(3, 0))[:, 0]


def surface_pull(points: torch.Tensor, nearest: torch.Tensor, corners: torch.Tensor, bary: torch.Tensor,
                 vertex_area: torch.Tensor, clip: float = SURFACE_AREA_CLIP) -> torch.Tensor:
    """(V, 3) the surface term's pull on every vertex (a gradient: the step moves against it): the
    samples `points` (n, 3) at bary (n, 3) in the faces with vertices corners (n, 3), each pulled by
    2 (p - q) toward its nearest target point q = nearest (n, 3), averaged per vertex with the
    barycentric weights and scaled by min(vertex_area (V,) / its median, clip). A vertex with no
    sample gets none."""
    pull = 2.0 * (points - nearest)  # (n, 3)
    flat = corners.reshape(-1)  # (3n,), corner by corner, sample by sample
    w = bary.reshape(-1, 1)
    V = vertex_area.shape[0]
    total = torch.zeros((V, 3), dtype=pull.dtype, device=pull.device).index_add_(0, flat, w * pull.repeat_interleave(3, 0))
    weight = torch.zeros((V, 1), dtype=pull.dtype, device=pull.device).index_add_(0, flat, w)
    scale = (vertex_area / vertex_area.median().clamp_min(1e-300)).clamp(max=clip).unsqueeze(-1)
    return torch.where(weight > 0, total / weight.clamp_min(1e-300), torch.zeros_like(total)) * scale


def face_centroids(x: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """(..., F, 3) the centroid of every face (F, 3) of x (..., V, 3), a batch or one mesh."""
    return x[..., faces, :].mean(-2)


def centroid_pull(x: torch.Tensor, faces: torch.Tensor, centroids: torch.Tensor, nearest: torch.Tensor,
                  vertex_area: torch.Tensor, clip: float = SURFACE_AREA_CLIP) -> torch.Tensor:
    """(V, 3) `surface_pull` with one point per face of x (V, 3), its centroid (centroids (F, 3),
    `face_centroids`), pulled toward nearest (F, 3) (its nearest target point) and weighted by the
    face's area: a vertex moves by the area-weighted mean pull of its faces' centroids, times
    min(vertex_area (V,) / its median, clip)."""
    corners = x[faces]  # (F, 3, 3)
    area = torch.linalg.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]).norm(dim=-1) / 2.0
    weights = (area / 3.0).unsqueeze(-1).expand(-1, 3)  # each corner's share of its face's pull
    return surface_pull(centroids, nearest, faces, weights, vertex_area, clip)
