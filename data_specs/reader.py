"""`TrajectoryStore`: the one read-only view of a trajectory store that every reader uses.

It validates the store once (`validate_store`: schema version, shapes, dtypes, frame times) and
then answers in the schema's terms -- frames, target points and normals, the template, splits,
completion, provenance -- with verified reads (`read_shape`: a damaged or missing chunk is a
StoreError naming the shape and the fix, never NaN).  The array names live in `store.ARRAYS`
and here, nowhere else.

It holds a path and the validated `StoreInfo`, not an open handle, so it pickles into DataLoader
workers and reopens the group lazily in each process.
"""

from __future__ import annotations

import hashlib
from functools import cached_property
from pathlib import Path

import numpy as np
import zarr

from .store import SPLITS, StoreError, StoreInfo, read_shape, validate_store

__all__ = ["TrajectoryStore"]


class TrajectoryStore:
    """A validated trajectory store, read-only.

    Args:
        path: the store folder (trajectories.zarr).
        require_complete: refuse a store whose DDK has not finished (naming the fix).
        check_values: also check that frame t=T of a few complete shapes is the template.
    """

    def __init__(self, path: str | Path, require_complete: bool = False, check_values: bool = True):
        self.path = str(path)
        self.info: StoreInfo = validate_store(self.path, require_complete=require_complete, check_values=check_values)
        self._group: zarr.Group | None = None

    def __getstate__(self) -> dict:
        return {"path": self.path, "info": self.info, "_group": None}

    def __repr__(self) -> str:
        return f"TrajectoryStore({self.path!r}: {self.info.n_complete}/{self.info.n_shapes} complete)"

    @property
    def group(self) -> zarr.Group:
        if self._group is None:
            self._group = zarr.open_group(self.path, mode="r")
        return self._group

    # ---- metadata ---------------------------------------------------------------------------
    @property
    def attrs(self) -> dict:
        return dict(self.group.attrs)

    @property
    def frames_per_chunk(self) -> int:
        """Frames per chunk of `frames` (a training unit reads one chunk)."""
        return int(self.group["frames"].chunks[1])

    @property
    def template_vertices(self) -> np.ndarray:
        """(V, 3) float32, frame t=T of every shape."""
        return np.asarray(self.group["template_vertices"][:])

    @property
    def template_faces(self) -> np.ndarray:
        """(F, 3) int32; F = 0 for point clouds."""
        return np.asarray(self.group["template_faces"][:])

    @cached_property
    def shape_ids(self) -> list[str]:
        return [str(s) for s in self.group["shape_id"][:]]

    @cached_property
    def source_paths(self) -> list[str]:
        return [str(s) for s in self.group["source_path"][:]]

    @property
    def final_chamfer(self) -> np.ndarray:
        """(S,) float32, NaN for shapes not complete."""
        return np.asarray(self.group["final_chamfer"][:])

    @property
    def kernel_runs(self) -> np.ndarray:
        """(S,) uint8: which try wrote each shape, 2 k + r: r = 0 the spec's [ddk], 1 its retry_with,
        k its noise restart (0 = the shape's own seed; all 0 in a store without the optional
        kernel_run array)."""
        if "kernel_run" not in self.group.array_keys():
            return np.zeros(int(self.attrs["n_shapes"]), np.uint8)
        return np.asarray(self.group["kernel_run"][:], np.uint8)

    def row(self, name: str) -> int:
        """The store row of a shape given by its id (or its index, as text); ValueError otherwise."""
        ids = self.shape_ids
        if name in ids:
            return ids.index(name)
        if name.isdigit() and int(name) < len(ids):
            return int(name)
        raise ValueError(f"no shape {name!r} in {self.path}; shape ids start {ids[:5]} (an index works too)")

    def shapes(self, split: str | None = None) -> np.ndarray:
        """Store rows of the complete shapes of `split` (train/val/test; None or "all": every split)."""
        keep = self.info.complete.copy()
        if split not in (None, "all"):
            if split not in SPLITS:
                raise ValueError(f"split must be one of {', '.join(SPLITS)} or all, got {split!r}")
            keep &= self.info.split == SPLITS[split]
        return np.flatnonzero(keep)

    def inputs_digest(self) -> str:
        """sha256 over what the store was built from, shape by shape: source content hashes, shape
        ids, splits and completion. Two stores of one spec made from other inputs differ here."""
        g = self.group
        h = hashlib.sha256()
        for name in ("shape_id", "source_sha256"):
            h.update("\n".join(str(v) for v in np.asarray(g[name][:])).encode())
        for name in ("split", "complete"):
            h.update(np.ascontiguousarray(np.asarray(g[name][:]).astype(np.int64)).tobytes())
        return h.hexdigest()

    # ---- per-shape reads (verified) ---------------------------------------------------------
    def frames(self, shape: int, frames: slice | int = slice(None)) -> np.ndarray:
        """(K', V, 3) frames of one shape (or (V, 3) for an int frame index), t = 0 first."""
        return read_shape(self.group, "frames", int(shape), frames, where=self.path)

    def target_points(self, shape: int) -> np.ndarray:
        """(M, 3) the shape's normalised surface samples (the data)."""
        return read_shape(self.group, "target_points", int(shape), where=self.path)

    def target_normals(self, shape: int) -> np.ndarray:
        """(M, 3) unit normals at the target points."""
        return read_shape(self.group, "target_normals", int(shape), where=self.path)

    def data_ends(self, shapes) -> np.ndarray:
        """(n, V, 3) frame t=0 (the DDK's last state) of each store row of `shapes`."""
        return np.stack([self.frames(s, 0) for s in shapes]).astype(np.float32)

    def targets(self, shapes) -> np.ndarray:
        """(n, M, 3) float32 target points of each store row of `shapes`."""
        return np.stack([self.target_points(s) for s in shapes]).astype(np.float32)

    def target_clouds(self, split: str | None = None) -> np.ndarray:
        """(n, M, 3) float32 target points of every complete shape of `split`."""
        rows = self.shapes(split)
        if not len(rows):
            raise StoreError(f"{self.path}: no complete shapes in split {split or 'all'!r}")
        return self.targets(rows)
