"""Headless drawing of one mesh or point cloud on a matplotlib Axes, coloured by a per-vertex value.

The projection is orthographic and done in numpy; triangles (or points) are painted far to
near as 2D collections, which is much faster than ``mplot3d`` for 10k-face meshes.  A
`Camera` is fixed by the caller, so consecutive animation frames share one view and scale.

Coordinates are the data's own, with +y up (the convention of the stores' shapes).  A view is
``(elevation, azimuth)`` in degrees: azimuth 0 looks at the shape from +z (the front of the
faces), positive azimuth turns the camera toward +x, elevation lifts it above the horizon.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
from matplotlib.collections import PolyCollection  # noqa: E402
from matplotlib.colors import Colormap, Normalize  # noqa: E402

_AMBIENT = 0.3


@dataclass(frozen=True)
class Camera:
    """Orthographic camera: `centre` (3,) and `radius` (data units) frame the view."""

    centre: np.ndarray
    radius: float
    elevation: float = 20.0
    azimuth: float = 30.0

    @classmethod
    def framing(cls, points: np.ndarray, elevation: float = 20.0, azimuth: float = 30.0) -> "Camera":
        """A camera that keeps every point of `points` (..., 3), e.g. a whole trajectory, in view."""
        flat = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        centre = (flat.min(axis=0) + flat.max(axis=0)) / 2.0
        radius = float(np.linalg.norm(flat - centre, axis=1).max())
        return cls(centre, radius if radius > 0 else 1.0, elevation, azimuth)

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Screen-right, screen-up and towards-camera unit vectors (3,) in data coordinates."""
        e, a = math.radians(self.elevation), math.radians(self.azimuth)
        towards = np.array([math.cos(e) * math.sin(a), math.sin(e), math.cos(e) * math.cos(a)])
        right = np.array([math.cos(a), 0.0, -math.sin(a)])
        return right, np.cross(towards, right), towards

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """points (N, 3) -> screen coordinates (N, 2) and depth towards the camera (N,)."""
        right, up, towards = self.basis()
        rel = np.asarray(points, dtype=np.float64) - self.centre
        return np.stack([rel @ right, rel @ up], axis=1), rel @ towards

    def frame_axes(self, ax) -> None:
        limit = 1.05 * self.radius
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
    screen, depth = camera.project(vertices)
    right, up, towards = camera.basis()
    tri = np.asarray(vertices, dtype=np.float64)[faces]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(normals, axis=1)
    facing = normals @ towards
    keep = (length > 0) & (facing > 0) if cull else length > 0
    index = np.flatnonzero(keep)
    order = index[np.argsort(depth[faces[index]].mean(axis=1), kind="stable")]  # far first
    light = towards + 0.6 * up + 0.4 * right
    light /= np.linalg.norm(light)
    cosine = (normals[order] @ light) / length[order]
    lambert = np.clip(cosine if cull else np.abs(cosine), 0.0, 1.0)
    shade = _AMBIENT + (1.0 - _AMBIENT) * lambert
    base = cmap(norm(np.asarray(values, dtype=np.float64)[faces[order]].mean(axis=1)))[:, :3]
    colours = np.clip(base * shade[:, None], 0.0, 1.0)
    # edges in the face colour hide the hairline seams antialiasing leaves between polygons
    collection = PolyCollection(screen[faces[order]], facecolors=colours, edgecolors=colours, linewidths=0.3)
    ax.add_collection(collection)
    camera.frame_axes(ax)
    return collection


def draw_points(ax, points: np.ndarray, camera: Camera, values: np.ndarray, cmap: Colormap, norm: Normalize):
    """Points (N, 3) painted far to near, coloured by `values` (N,) through `norm` and `cmap`."""
    screen, depth = camera.project(points)
    order = np.argsort(depth, kind="stable")
    size = float(np.clip(2.5 * math.sqrt(2048 / len(screen)), 0.3, 5.0))
    artist = ax.scatter(screen[order, 0], screen[order, 1], c=np.asarray(values)[order], cmap=cmap, norm=norm,
                        s=size, linewidths=0)
    camera.frame_axes(ax)
    return artist
