"""Templates X(T): unit sphere mesh, Gaussian noise, and the data-driven average shape."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from scipy.spatial import ConvexHull

from .ddk import DDKConfig, DeformationKernel


def fibonacci_sphere(n: int) -> np.ndarray:
    """(n, 3) float64 points spread almost uniformly on the unit sphere (golden-angle spiral)."""
    i = np.arange(n, dtype=np.float64) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(1.0 - z * z)
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def sphere_mesh(n_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """A unit sphere triangle mesh with exactly n_vertices vertices.

    The convex hull of a Fibonacci spiral is a Delaunay triangulation of the sphere: near-equal
    triangles everywhere (no poles as in a UV sphere) and any vertex count (an icosphere only
    has 10 * 4^s + 2).  Returns vertices (V, 3) float64 and outward faces (F, 3) int64, F = 2V - 4.
    """
    if n_vertices < 4:
        raise ValueError(f"sphere_mesh: need at least 4 vertices, got {n_vertices}")
    v = fibonacci_sphere(n_vertices)
    faces = ConvexHull(v).simplices.astype(np.int64)
    # Orient outward: the face normal must point away from the centre.
    a, b, c = v[faces[:, 0]], v[faces[:, 1]], v[faces[:, 2]]
    inward = (np.cross(b - a, c - a) * (a + b + c)).sum(1) < 0
    faces[inward] = faces[inward][:, ::-1]
    return v, faces


def gaussian_points(n: int, std: float, seed: int) -> np.ndarray:
    """(n, 3) float64 isotropic Gaussian noise, the paper's 'randomly sampled noise point cloud'."""
    return np.random.default_rng(seed).normal(0.0, std, size=(n, 3))


def average_shape(
    shapes: torch.Tensor,
    init: torch.Tensor,
    config: DDKConfig,
    steps: int,
    batch: int,
    seed: int,
    progress: Callable[[int], None] | None = None,
) -> torch.Tensor:
    """The paper's data-driven X(T): DDK applied across many training shapes.

    Every step moves the current shape along the mean DDK gradient toward a random minibatch of
    `batch` training shapes, so the result settles where the pulls of the whole set balance:
    an average shape in the chamfer sense, with the potential term keeping points spread.

    Args:
        shapes: (S, M, 3) training target points. init: (V, 3) starting points (e.g. Gaussian).
        config: point-cloud DDK weights and step (noise is not used).
    Returns: (V, 3)
    """
    gen = torch.Generator().manual_seed(seed)
    kernel = DeformationKernel(config, init)
    x = init.clone().unsqueeze(0)
    S = shapes.shape[0]
    for j in range(steps):
        pick = torch.randperm(S, generator=gen)[: min(batch, S)]
        targets = kernel.prepare(shapes[pick])
        grad, _ = kernel.gradient(x.expand(len(pick), -1, -1), targets, chamfer=False)
        x = x - config.eta * grad.mean(0, keepdim=True)
        if progress is not None:
            progress(j + 1)
    return x[0]
