"""Mesh connectivity the DDK terms need, built once per template with trimesh."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import trimesh


@dataclass(frozen=True)
class MeshTopology:
    """Connectivity of a template with V vertices.

    Attributes:
        edges: (E, 2) int64 unique undirected edges (i < j).
        pairs: (2E, 2) int64 directed neighbour pairs (p, k), k in N(p): both directions of every edge.
        degree: (V,) float |N(p)| (at least 1, so isolated vertices do not divide by zero).
        faces: (F, 3) int64 the triangles (outward-oriented for outward normals).
    """

    edges: torch.Tensor
    pairs: torch.Tensor
    degree: torch.Tensor
    faces: torch.Tensor

    @property
    def n_vertices(self) -> int:
        return int(self.degree.shape[0])

    def to(self, device: torch.device | str, dtype: torch.dtype = torch.float32) -> "MeshTopology":
        return MeshTopology(self.edges.to(device), self.pairs.to(device), self.degree.to(device, dtype),
                            self.faces.to(device))


def topology_from_faces(faces: np.ndarray, n_vertices: int) -> MeshTopology:
    """Edges and neighbour lists of a triangle mesh (faces (F, 3) int)."""
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if faces.size == 0:
        raise ValueError("topology_from_faces: the template has no faces (point-cloud templates have no mesh terms)")
    if faces.min() < 0 or faces.max() >= n_vertices:
        raise ValueError(f"topology_from_faces: face indices must lie in [0, {n_vertices}), got [{faces.min()}, {faces.max()}]")
    mesh = trimesh.Trimesh(vertices=np.zeros((n_vertices, 3)), faces=faces, process=False, validate=False)
    edges = np.sort(np.asarray(mesh.edges_unique, dtype=np.int64), axis=1)
    pairs = np.concatenate([edges, edges[:, ::-1]], axis=0)
    degree = np.bincount(pairs[:, 0], minlength=n_vertices).astype(np.float64)
    return MeshTopology(
        edges=torch.from_numpy(np.ascontiguousarray(edges)),
        pairs=torch.from_numpy(np.ascontiguousarray(pairs)),
        degree=torch.from_numpy(np.maximum(degree, 1.0)),
        faces=torch.from_numpy(np.ascontiguousarray(faces)),
    )
