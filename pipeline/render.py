"""Headless PNG figures of point clouds and meshes (matplotlib, Agg backend).

Projection is orthographic, done in numpy by the shared `data_specs.camera.Camera`, then drawn
as 2D collections: faces are back-face culled and painted far to near, points are painted far
to near.  That is much faster than ``mplot3d`` (which re-projects and re-sorts on draw) and
keeps 10 panels of 2048 points or 5k-face meshes well under 2 s.

A view is ``(elevation, azimuth)`` in degrees in the project's one convention (documented in
`data_specs/camera.py`, the same as the trainer's animations): +y is up, azimuth 0 looks from
+z, positive azimuth moves the camera toward +x, elevation lifts it above the horizon.  The
default three-quarter view (20, 120) looks from between +x and -z.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
from matplotlib import colormaps  # noqa: E402
from matplotlib.collections import PolyCollection  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from data_specs.camera import Camera, View, shade_faces  # noqa: E402

_PANEL_INCHES = 2.2
_DPI = 100
_MAX_FACES_PER_PANEL = 12000  # render_meshes decimates larger meshes for display (strips never do)
_MESH_COLOR = np.array([0.62, 0.72, 0.86])
_AMBIENT = 0.28
_POINTS_CMAP = "viridis"
# Three-quarter views from between +x and -z (the pictures' look before the shared convention)
DEFAULT_VIEW: View = (20.0, 120.0)
DEFAULT_MESH_VIEWS: tuple[View, ...] = ((20.0, 120.0), (20.0, 210.0))


def render_points(points_list: Sequence[np.ndarray], path: str | Path, titles: Sequence[str] | None = None,
                  cols: int = 5, views: Sequence[View] = (DEFAULT_VIEW,)) -> Path:
    """Write a PNG grid of point clouds, coloured by height, one panel per (cloud, view).

    Args:
        points_list: clouds, each (N, 3) in any units (each panel is scaled to its cloud).
        path: output .png path (parent folders are created).
        titles: one per cloud, shown above its first view.
        cols: clouds per row.
        views: (elevation, azimuth) pairs in degrees (`data_specs.camera` convention).
    """
    items = [_as_points(p) for p in points_list]
    frames = [Camera.framing(p) for p in items]
    return _grid(items, None, frames, path, titles, cols, views)


def render_meshes(meshes: Sequence[tuple[np.ndarray, np.ndarray]], path: str | Path,
                  titles: Sequence[str] | None = None, cols: int = 5,
                  views: Sequence[View] = DEFAULT_MESH_VIEWS) -> Path:
    """Write a PNG grid of Lambert-shaded triangle meshes, one panel per (mesh, view).

    Args:
        meshes: (vertices (V, 3), faces (F, 3)) pairs; meshes over 12000 faces are decimated
            for display only.
        path: output .png path; titles: one per mesh; cols: meshes per row;
        views: (elevation, azimuth) pairs in degrees (`data_specs.camera` convention).
    """
    items = [_decimated_for_display(_as_points(v), _display_faces(v, f)) for v, f in meshes]
    frames = [Camera.framing(v) for v, _ in items]
    return _grid([v for v, _ in items], [f for _, f in items], frames, path, titles, cols, views)


def render_strip(frames: Sequence[np.ndarray], faces_or_None: np.ndarray | None, path: str | Path,
                 titles: Sequence[str] | None = None, view: View = DEFAULT_VIEW,
                 points: np.ndarray | None = None, points_title: str = "target points") -> Path:
    """Write one row of frames, e.g. the progressive deformation of a template into a shape.

    All panels share one scale and centre, so growth and motion between frames show.  Every
    face is drawn (a strip is one connectivity; dropping faces would leave holes).

    Args:
        frames: (V, 3) vertex positions (or points) per frame.
        faces_or_None: (F, 3) faces shared by every frame (meshes), or None (point clouds).
        path: output .png path; titles: one per frame; view: (elevation, azimuth) in degrees
            (`data_specs.camera` convention).
        points: an (M, 3) cloud drawn as a last panel (the target the frames move toward),
            titled ``points_title``.
    """
    items = [_as_points(v) for v in frames]
    faces = None if faces_or_None is None else _display_faces(items[0], faces_or_None)
    panel_faces = None if faces is None else [faces] * len(items)
    if points is not None:
        items.append(_as_points(points))
        panel_faces = None if panel_faces is None else panel_faces + [None]
        titles = None if titles is None else [*titles, points_title]
    shared = Camera.framing(np.concatenate(items))
    return _grid(items, panel_faces, [shared] * len(items), path, titles, len(items), (view,))


# ----------------------------------------------------------------------------- layout


def _grid(items: list[np.ndarray], faces: list[np.ndarray | None] | None, frames: list[Camera],
          path: str | Path, titles: Sequence[str] | None, cols: int, views: Sequence[View]) -> Path:
    if not items:
        raise ValueError("nothing to render: the list of shapes is empty")
    if titles is not None and len(titles) != len(items):
        raise ValueError(f"got {len(titles)} titles for {len(items)} shapes")
    views = list(views)
    cols = max(1, min(cols, len(items)))
    rows = math.ceil(len(items) / cols)
    n_cols = cols * len(views)
    figure = Figure(figsize=(_PANEL_INCHES * n_cols, _PANEL_INCHES * rows), dpi=_DPI)
    for index, vertices in enumerate(items):
        for v_index, view in enumerate(views):
            ax = figure.add_subplot(rows, n_cols, (index // cols) * n_cols + (index % cols) * len(views) + v_index + 1)
            mesh_faces = None if faces is None else faces[index]
            _draw(ax, vertices, mesh_faces, frames[index].looking(*view))
            if titles is not None and v_index == 0:
                ax.set_title(str(titles[index]), fontsize=8)
    figure.subplots_adjust(left=0.01, right=0.99, bottom=0.01, top=0.92 if titles is not None else 0.99,
                           wspace=0.02, hspace=0.12)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=_DPI)
    return path


def _draw(ax, vertices: np.ndarray, faces: np.ndarray | None, camera: Camera):
    """One panel: points coloured by height (data y) or a shaded mesh, seen by `camera`."""
    if faces is None:
        artist = _draw_points(ax, vertices, camera)
    else:
        artist = _draw_mesh(ax, vertices, faces, camera)
    limit = camera.limit()
    ax.set_xlim(-limit, limit)
    ax.set_ylim(-limit, limit)
    ax.set_aspect("equal")
    ax.set_axis_off()
    return artist


def _draw_points(ax, vertices: np.ndarray, camera: Camera):
    screen, depth = camera.project(vertices)
    order = np.argsort(depth, kind="stable")  # far first
    height = vertices[:, 1]
    span = max(float(np.ptp(height)), 1e-12)
    colours = colormaps[_POINTS_CMAP]((height - height.min()) / span)
    size = float(np.clip(2.0 * math.sqrt(2048 / len(screen)), 0.2, 4.0))
    return ax.scatter(screen[order, 0], screen[order, 1], c=colours[order], s=size, linewidths=0)


def _draw_mesh(ax, vertices: np.ndarray, faces: np.ndarray, camera: Camera) -> PolyCollection:
    # outward faces whose normal points away are hidden behind the front of a closed surface
    screen, _ = camera.project(vertices)
    order, lambert = shade_faces(vertices, faces, camera, cull=True)
    shade = _AMBIENT + (1.0 - _AMBIENT) * lambert
    colours = np.clip(_MESH_COLOR[None, :] * shade[:, None], 0.0, 1.0)
    # edges in the face colour hide the hairline seams antialiasing leaves between polygons
    collection = PolyCollection(screen[faces[order]], facecolors=colours, edgecolors=colours, linewidths=0.3)
    ax.add_collection(collection)
    return collection


# ----------------------------------------------------------------------------- geometry


def _as_points(points: np.ndarray) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise ValueError(f"expected a non-empty (N, 3) array, got shape {points.shape}")
    return points


def _display_faces(vertices: np.ndarray, faces: np.ndarray | None) -> np.ndarray | None:
    if faces is None:
        return None
    faces = np.asarray(faces, dtype=np.int64)
    if faces.ndim != 2 or faces.shape[1] != 3 or (len(faces) and (faces.min() < 0 or faces.max() >= len(vertices))):
        raise ValueError(f"expected (F, 3) faces indexing {len(vertices)} vertices, got shape {faces.shape}")
    return faces


def _decimated_for_display(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if len(faces) <= _MAX_FACES_PER_PANEL:
        return vertices, faces
    from pipeline.io.meshes import decimate  # pymeshlab is imported only when a mesh is large

    return decimate(vertices, faces, _MAX_FACES_PER_PANEL)
