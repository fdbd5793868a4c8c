"""Mock trajectory stores for trainer tests: valid under the schema, made without `pipeline`."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .store import create_store, write_shape


def mock_trajectory_store(
    path: str | Path,
    n_shapes: int = 4,
    steps: int = 10,
    interval: int = 2,
    n_points: int = 64,
    seed: int = 0,
    complete: bool = True,
    task: str = "pointcloud",
    quantum_bits: int = 0,
    shared_directions: bool = False,
):
    """Write a store whose frames move linearly from a Gaussian template to random ellipsoids.

    Frame k (t = k * interval) is ``target + (t / steps) * (template - target)``, so frame
    K-1 is exactly the template and frame 0 the target, as the schema requires.
    With `shared_directions` every shape scales the same unit directions (its points in
    correspondence, as a DDK's data ends are), so the shapes differ by their three axes alone.
    Returns the zarr group.
    """
    rng = np.random.default_rng(seed)
    template = rng.normal(0.0, 0.3, size=(n_points, 3)).astype(np.float32)
    directions = rng.normal(size=(1 if shared_directions else n_shapes, n_points, 3)).repeat(
        n_shapes if shared_directions else 1, axis=0)
    directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
    axes = rng.uniform(0.2, 0.5, size=(n_shapes, 1, 3))
    targets = (directions * axes).astype(np.float32)
    shape_ids = [f"mock_{i:04d}" for i in range(n_shapes)]
    group = create_store(
        path, task=task, template_vertices=template, template_faces=np.zeros((0, 3), np.int32),
        target_points=targets, target_normals=directions.astype(np.float32), shape_id=shape_ids,
        source_path=[f"mock://{s}" for s in shape_ids], source_sha256=["0" * 64] * n_shapes,
        split=np.zeros(n_shapes, np.uint8), steps=steps, interval=interval, normalization="none",
        spec={"mock": True}, spec_sha256="mock", pipeline_version="mock", quantum_bits=quantum_bits,
    )
    template = np.asarray(group["template_vertices"][:])  # snapped to the storage grid
    if complete:
        t = np.arange(0, steps + 1, interval, dtype=np.float32) / steps  # (K,)
        for s in range(n_shapes):
            frames = targets[s][None] + t[:, None, None] * (template[None] - targets[s][None])
            frames[-1] = template
            write_shape(group, s, frames, final_chamfer=0.0)
    return group
