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
(a thin leg's long faces made the unclipped sum diverge on the deer). Letters: V vertices, F
faces, n samples. Units: the mesh's own.
"""

from __future__ import annotations

import numpy as np
import torch

SURFACE_AREA_CLIP = 16.0  # the most a vertex's pull is scaled by its area over the median (4 held beast's web)


def sample_faces(x: np.ndarray, faces: np.ndarray, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """n points uniform over the surface of (x (V, 3), faces (F, 3)): their faces (n,) int64,
    each chosen in proportion to its area, and barycentric coordinates (n, 3), uniform in it."""
    a, b, c = x[faces[:, 0]], x[faces[:, 1]], x[faces[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    cdf = np.cumsum(area)
    face = np.minimum(np.searchsorted(cdf, rng.random(n) * cdf[-1], side="right"), len(faces) - 1)
    r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
    bary = np.stack([1.0 - r1, r1 * (1.0 - r2), r1 * r2], axis=1)
    return face.astype(np.int64), bary


def sample_points(x: torch.Tensor, faces: torch.Tensor, face: torch.Tensor, bary: torch.Tensor) -> torch.Tensor:
    """(n, 3) the points at barycentric coordinates bary (n, 3) of faces[face] (n,) of x (V, 3)."""
    return (bary.unsqueeze(-1) * x[faces[face]]).sum(1)


def surface_pull(x: torch.Tensor, faces: torch.Tensor, face: torch.Tensor, bary: torch.Tensor,
                 nearest: torch.Tensor, clip: float = SURFACE_AREA_CLIP) -> torch.Tensor:
    """(V, 3) the surface term's pull on every vertex of x (V, 3) (a gradient: the step moves
    against it): the samples at bary (n, 3) in faces[face] (n,), each pulled by 2 (p - q) toward
    its nearest target point q = nearest (n, 3), averaged per vertex with the barycentric weights
    and scaled by min(vertex area / median vertex area, clip). A vertex with no sample gets none."""
    p = sample_points(x, faces, face, bary)
    pull = 2.0 * (p - nearest)  # (n, 3)
    corners = faces[face].reshape(-1)  # (3n,)
    w = bary.reshape(-1, 1)
    V = x.shape[0]
    total = torch.zeros((V, 3), dtype=x.dtype, device=x.device).index_add_(0, corners, (w * pull.repeat_interleave(3, 0)))
    weight = torch.zeros((V, 1), dtype=x.dtype, device=x.device).index_add_(0, corners, w)
    a, b, c = x[faces[:, 0]], x[faces[:, 1]], x[faces[:, 2]]
    third = torch.linalg.cross(b - a, c - a).norm(dim=-1, keepdim=True) / 6.0  # (F, 1)
    area = torch.zeros((V, 1), dtype=x.dtype, device=x.device).index_add_(0, faces.reshape(-1), third.repeat_interleave(3, 0))
    scale = (area / area.median().clamp_min(1e-300)).clamp(max=clip)
    return torch.where(weight > 0, total / weight.clamp_min(1e-300), torch.zeros_like(total)) * scale
