"""Self-intersections of a triangle mesh, found and smoothed away locally (mesh DDK, `untangle_every`).

Where the deforming sphere folds over itself (a stretched spike such as the bunny's far ear,
homer's hand) or two of its sheets cross (a curtain between two legs), faces that are not
neighbours intersect. The chamfer does not see it: both sheets lie near the target. The kernel
therefore checks the mesh every few steps and moves the vertices of the intersecting faces, and
their one-ring, a fraction of the way to the mean of their neighbours (the umbrella operator).
A fold flattens within a few such passes; the steps in between fit the surface to the target
again, so the fit loses little (data_specs/README.md, "Sphere to mesh, untangled").

The kernel's test is the compiled :func:`.crossings.crossing_faces`, about 2.3x faster than
pymeshlab's per-face self-intersection selection (`self_intersection_mask` below, the one
`ddm-pipeline quality` counts; `python -m bench mesh`, crossing test row). The two find the same
faces on the shared meshes and on the folded spheres of `tests/test_crossings.py`, and the
shipped mesh spec's trajectories are bit-identical with either (data_specs/README.md, "Sphere to
mesh, untangled"), so `quality` stays an independent yardstick. Letters: V vertices, F faces.
"""

from __future__ import annotations

import numpy as np
import pymeshlab
import scipy.sparse as sp
import torch

from .crossings import crossing_faces, require_finite
from .fused_cpu import csr_neighbours
from .orientation_guard import clip_reversing_step, face_normals_unnormalised
from .topology import MeshTopology

UMBRELLA_FRACTION = 0.5  # of the way to the neighbours' mean, per pass (0.5: a fold flattens in a few passes)
FINAL_PASSES = 30  # at most, after the last step: the final frame is left with none where this suffices


def self_intersection_mask(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) bool: the faces that intersect another face of the same mesh (vertices (V, 3), faces (F, 3)).

    A face listed twice intersects its copy. Raises ValueError on a non-finite vertex: pymeshlab
    would report no intersection at all for such a mesh."""
    vertices = np.asarray(vertices)
    require_finite(vertices)
    meshset = pymeshlab.MeshSet()
    meshset.add_mesh(pymeshlab.Mesh(np.ascontiguousarray(vertices, dtype=np.float64),
                                    np.ascontiguousarray(faces, dtype=np.int32)))
    meshset.compute_selection_by_self_intersections_per_face()
    return np.asarray(meshset.current_mesh().face_selection_array(), dtype=bool)


class Untangler:
    """Local umbrella smoothing of the self-intersecting faces of meshes on one topology."""

    def __init__(self, topo: MeshTopology):
        self.faces = np.ascontiguousarray(topo.faces.cpu().numpy(), dtype=np.int64)
        offsets, neighbours, self.degree = csr_neighbours(topo)  # the one-rings, degree at least 1
        V = topo.n_vertices
        self.adjacency = sp.csr_matrix((np.ones(len(neighbours)), neighbours, offsets), shape=(V, V))

    def untangle(self, x: np.ndarray, passes: int, fraction: float = UMBRELLA_FRACTION,
                 count_left: bool = True, keep_orientation: int | None = None) -> tuple[np.ndarray, int | None]:
        """Up to `passes` passes over x (V, 3) float64: each finds the self-intersecting faces and
        moves their vertices and those vertices' neighbours `fraction` of the way to the mean of
        their neighbours; it stops early when none is left. Returns (x moved (a copy), the number of
        self-intersecting faces left: 0 when a pass found none, else counted after the last pass
        with `count_left`, None without it, which spares one test).

        keep_orientation: None, or a number of halvings: then no face may turn against its
        orientation in the input x. A pass that would turn one has that face's vertices' moves
        halved up to this many times, then undone (:func:`.orientation_guard.clip_reversing_step`
        against the input's normals). A face rig rolls the lips inward, fully over; unguarded,
        the umbrella unrolls them (docs/face_expressions.md, "Flipped faces")."""
        x = np.array(x, dtype=np.float64)
        faces_t = torch.from_numpy(self.faces)
        reference = None if keep_orientation is None else face_normals_unnormalised(torch.from_numpy(x)[None], faces_t)
        for _ in range(passes):
            crossing = crossing_faces(x, self.faces)
            if not crossing.any():
                return x, 0
            active = np.zeros(len(x), dtype=bool)
            active[self.faces[crossing].ravel()] = True
            active |= (self.adjacency @ active.astype(np.float64)) > 0
            umbrella = (self.adjacency @ x) / self.degree[:, None] - x
            moved = x.copy()
            moved[active] += fraction * umbrella[active]
            if reference is not None:
                moved = clip_reversing_step(torch.from_numpy(x)[None], torch.from_numpy(moved)[None], faces_t,
                                            keep_orientation, reference_normals=reference)[0][0].numpy()
            x = moved
        return x, (int(crossing_faces(x, self.faces).sum()) if count_left else None)
