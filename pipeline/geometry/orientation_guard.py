"""A DDK step that turns no face over: step clipping on triangle orientation (`orientation_backtracks`).

With large steps (the mesh kernel's eta = 1 while the sphere first shrinks into the target) a
face can collapse through zero area and come out the other way round within one step. The
chamfer and the edge term do not undo that: the face stays folded. Issue #14 names the remedy,
an injectivity-preserving step: where a face's normal turns against its normal before the step,
its vertices' step is halved, again while some face is still turned over, and undone after the
last halving. In 3D a face can also turn over slowly, by rotating; that is not a reversal within
a step and is left alone (`inverted_fraction` in `ddm-pipeline quality` counts both).

Pure torch, batch-generic (the same on the CPU and CUDA). Letters: B shapes, V vertices, F faces.
"""

from __future__ import annotations

import torch


def face_normals_unnormalised(x: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """(B, F, 3) cross products (b - a) x (c - a) of the faces (F, 3) of x (B, V, 3): twice each
    face's area along its normal."""
    a, b, c = x[:, faces[:, 0]], x[:, faces[:, 1]], x[:, faces[:, 2]]
    return torch.linalg.cross(b - a, c - a, dim=-1)


def reversed_faces(before_normals: torch.Tensor, x: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """(B, F) bool: the faces of x whose normal points against `before_normals` (B, F, 3). A face
    degenerate before or after (a zero normal) is not reversed."""
    return (before_normals * face_normals_unnormalised(x, faces)).sum(-1) < 0


def _vertices_of(faces: torch.Tensor, chosen: torch.Tensor, n_vertices: int) -> torch.Tensor:
    """(B, V) bool: the vertices of the chosen faces (B, F) bool."""
    counts = torch.zeros(chosen.shape[0], n_vertices, device=chosen.device, dtype=torch.int32)
    corners = chosen.to(torch.int32).unsqueeze(-1).expand(-1, -1, 3).reshape(chosen.shape[0], -1)
    counts.scatter_add_(1, faces.reshape(1, -1).expand(chosen.shape[0], -1), corners)
    return counts > 0


def clip_reversing_step(before: torch.Tensor, after: torch.Tensor, faces: torch.Tensor,
                        backtracks: int, reference_normals: torch.Tensor | None = None) -> tuple[torch.Tensor, int]:
    """The step before -> after (both (B, V, 3)) with no face turned over.

    Each round finds the faces whose normal after the step points against their normal before it
    (or against `reference_normals` (B, F, 3), when given: a fixed orientation that a series of
    steps must keep, which `before` must itself agree with) and moves their vertices half way back toward `before`; after `backtracks` rounds the
    vertices of the faces still turned over are put back at `before` (again until none is, which
    ends: a step fully undone turns nothing over). Other vertices keep their whole step.

    Returns (the clipped positions (B, V, 3), the number of faces turned over by the unclipped
    step, summed over the batch)."""
    before_normals = face_normals_unnormalised(before, faces) if reference_normals is None else reference_normals
    bad = reversed_faces(before_normals, after, faces)
    n_reversed = int(bad.sum())
    if n_reversed == 0:
        return after, 0
    x = after.clone()
    for _ in range(backtracks):
        move = _vertices_of(faces, bad, x.shape[1]).unsqueeze(-1)
        x = torch.where(move, 0.5 * (x + before), x)
        bad = reversed_faces(before_normals, x, faces)
        if not bad.any():
            return x, n_reversed
    while bad.any():
        x = torch.where(_vertices_of(faces, bad, x.shape[1]).unsqueeze(-1), before, x)
        bad = reversed_faces(before_normals, x, faces)
    return x, n_reversed
