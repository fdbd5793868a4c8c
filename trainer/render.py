"""Headless drawing of one mesh or point cloud on a matplotlib Axes, coloured by a per-vertex value.

The projection is orthographic and done in numpy by the shared `data_specs.camera.Camera`
(re-exported here); triangles (or points) are painted far to near as 2D collections, which is
much faster than ``mplot3d`` for 10k-face meshes.  A `Camera` is fixed by the caller, so
consecutive animation frames share one view and scale.

A view is ``(elevation, azimuth)`` in degrees in the project's one convention (documented in
`data_specs/camera.py`, the same as the pipeline's PNGs): +y is up, azimuth 0 looks at the shape
from +z (the front of the faces), positive azimuth moves the camera toward +x, elevation lifts
it above the horizon.
"""

from __future__ import annotations

import math

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
from matplotlib.collections import PolyCollection  # noqa: E402
from matplotlib.colors import Colormap, Normalize  # noqa: E402

from data_specs.camera import Camera, shade_faces  # noqa: E402

__all__ = ["Camera", "draw_mesh", "draw_points", "frame_axes", "is_closed"]

_AMBIENT = 0.3


def frame_axes(ax, camera: Camera) -> None:
    """Show the camera's square of screen coordinates, equal aspect, without axes."""
    limit = camera.limit()
    ax.set_xlim(-limit, limit)
    ax.set_ylim(-limit, limit)
    ax.set_aspect("equal")
    ax.set_axis_off()


def is_closed(faces: np.ndarray) -> bool:
    """True when every undirected edge of faces (F, 3) is shared by exactly two faces."""
    edges = np.sort(np.asarray(faces)[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return bool(len(counts)) and bool(np.all(counts == 2))


def draw_mesh(ax, vertices: np.ndarray, faces: np.ndarray, camera: Camera, values: np.ndarray,
              cmap: Colormap, norm: Normalize, cull: bool = True) -> PolyCollection:
    """Lambert-shaded triangles, each coloured by the mean of `values` (V,) over its corners.

    Args:
        vertices: (V, 3); faces: (F, 3) vertex indices; camera: the fixed view.
        values: (V,) per-vertex scalar in data units, mapped through `norm` and `cmap`.
        cull: hide faces turned away from the camera (right for closed, outward-wound meshes);
            False lights both sides, for open meshes such as the face mask.
    """
    screen, _ = camera.project(vertices)
    order, lambert = shade_faces(vertices, faces, camera, cull=cull)  # far first
    shade = _AMBIENT + (1.0 - _AMBIENT) * lambert
    base = cmap(norm(np.asarray(values, dtype=np.float64)[faces[order]].mean(axis=1)))[:, :3]
    colours = np.clip(base * shade[:, None], 0.0, 1.0)
    # edges in the face colour hide the hairline seams antialiasing leaves between polygons
    collection = PolyCollection(screen[faces[order]], facecolors=colours, edgecolors=colours, linewidths=0.3)
    ax.add_collection(collection)
    frame_axes(ax, camera)
    return collection


def draw_points(ax, points: np.ndarray, camera: Camera, values: np.ndarray, cmap: Colormap, norm: Normalize):
    """Points (N, 3) painted far to near, coloured by `values` (N,) through `norm` and `cmap`."""
    screen, depth = camera.project(points)
    order = np.argsort(depth, kind="stable")
    size = float(np.clip(2.5 * math.sqrt(2048 / len(screen)), 0.3, 5.0))
    artist = ax.scatter(screen[order, 0], screen[order, 1], c=np.asarray(values)[order], cmap=cmap, norm=norm,
                        s=size, linewidths=0)
    frame_axes(ax, camera)
    return artist
