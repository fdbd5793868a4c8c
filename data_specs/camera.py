"""The one camera convention of every picture the project draws (numpy only, no plotting library).

Both sides draw their figures in their own modules (`pipeline/render.py`: the PNG grids and
strips; `trainer/render.py`: the animation frames) with matplotlib, which `data_specs` may not
import.  The maths that decides what a view shows lives here, so one ``(elevation, azimuth)``
gives the same picture everywhere.

Convention (data coordinates, right-handed, orthographic projection):

- **+y is up.**  Screen-up is the projection of +y (exactly +y at elevation 0).
- A view is ``(elevation, azimuth)`` in degrees.  **Azimuth 0 (at elevation 0) looks from +z**
  toward -z: the front of the faces, with +x to screen-right and +y to screen-up.
- **Positive azimuth moves the camera from +z toward +x**: a right-handed turn about +y,
  counter-clockwise seen from above.  Azimuth 90 looks from +x (screen-right is -z),
  180 from -z, 270 (or -90) from -x.
- **Positive elevation lifts the camera toward +y**: 90 looks straight down from +y (then
  screen-up is ``(-sin a, 0, -cos a)``: -z at azimuth 0).

The unit vector from the frame centre toward the camera is
``(cos e sin a, sin e, cos e cos a)``; screen-right is ``(cos a, 0, -sin a)``; screen-up is
``cross(towards, right) = (-sin e sin a, cos e, -sin e cos a)``.  A point p projects to
``((p - centre) . right, (p - centre) . up)``, and its depth (larger = nearer the camera) is
``(p - centre) . towards``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

View = tuple[float, float]

DEFAULT_VIEW: View = (20.0, 30.0)
# Faces look toward +z: a near-frontal view for them; other tasks get the three-quarter view.
TASK_VIEWS: dict[str, View] = {"face": (5.0, 20.0)}


def view_for_task(task: str, default: View = DEFAULT_VIEW) -> View:
    """The default (elevation, azimuth) of pictures of a task's shapes (`default` for tasks
    without a view of their own)."""
    return TASK_VIEWS.get(task, default)


def parse_view(text: str, option: str = "--view") -> View:
    """'ELEVATION,AZIMUTH' in degrees -> (elevation, azimuth); ValueError naming ``option``."""
    try:
        elevation, azimuth = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"{option}: expected 'ELEVATION,AZIMUTH' in degrees, e.g. 20,30; got {text!r}") from None
    if not (math.isfinite(elevation) and math.isfinite(azimuth)):
        raise ValueError(f"{option}: the angles must be finite, got {text!r}")
    return elevation, azimuth


def camera_basis(elevation: float, azimuth: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Screen-right, screen-up and towards-camera unit vectors (3,) in data coordinates (see the module)."""
    e, a = math.radians(elevation), math.radians(azimuth)
    towards = np.array([math.cos(e) * math.sin(a), math.sin(e), math.cos(e) * math.cos(a)])
    right = np.array([math.cos(a), 0.0, -math.sin(a)])
    return right, np.cross(towards, right), towards


@dataclass(frozen=True)
class Camera:
    """Orthographic camera: `centre` (3,) and `radius` (data units) frame the view, which shows the
    square [-1.05 radius, 1.05 radius]^2 of screen coordinates; `elevation`, `azimuth` in degrees."""

    centre: np.ndarray
    radius: float
    elevation: float = DEFAULT_VIEW[0]
    azimuth: float = DEFAULT_VIEW[1]

    @classmethod
    def framing(cls, points: np.ndarray, elevation: float = DEFAULT_VIEW[0],
                azimuth: float = DEFAULT_VIEW[1]) -> "Camera":
        """A camera that keeps every point of `points` (..., 3), e.g. a whole trajectory, in view:
        centred on their bounding box, radius their largest distance from that centre (1 if 0)."""
        flat = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        centre = (flat.min(axis=0) + flat.max(axis=0)) / 2.0
        radius = float(np.linalg.norm(flat - centre, axis=1).max())
        return cls(centre, radius if radius > 0 else 1.0, elevation, azimuth)

    def looking(self, elevation: float, azimuth: float) -> "Camera":
        """The same framing seen from another view."""
        return Camera(self.centre, self.radius, elevation, azimuth)

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Screen-right, screen-up and towards-camera unit vectors (3,) in data coordinates."""
        return camera_basis(self.elevation, self.azimuth)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """points (N, 3) -> screen coordinates (N, 2) and depth towards the camera (N,)."""
        right, up, towards = self.basis()
        rel = np.asarray(points, dtype=np.float64) - self.centre
        return np.stack([rel @ right, rel @ up], axis=1), rel @ towards

    def limit(self) -> float:
        """Half the side of the square of screen coordinates a panel shows."""
        return 1.05 * self.radius


def shade_faces(vertices: np.ndarray, faces: np.ndarray, camera: Camera,
                cull: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Which triangles to paint, far to near, and their Lambert factor under the camera's key light.

    The light comes from ``towards + 0.6 up + 0.4 right`` (above, right and in front of the
    camera).  Degenerate faces are dropped.

    Args:
        vertices: (V, 3); faces: (F, 3) vertex indices, wound outward (counter-clockwise seen
            from outside).
        cull: drop faces turned away from the camera (right for closed, outward-wound meshes);
            False keeps both sides and lights them alike (open meshes such as the face mask).

    Returns:
        order (K,) face indices, farthest first; lambert (K,) in [0, 1].
    """
    faces = np.asarray(faces, dtype=np.int64)
    vertices = np.asarray(vertices, dtype=np.float64)
    _, depth = camera.project(vertices)
    right, up, towards = camera.basis()
    tri = vertices[faces]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(normals, axis=1)
    keep = (length > 0) & (normals @ towards > 0) if cull else length > 0
    index = np.flatnonzero(keep)
    order = index[np.argsort(depth[faces[index]].mean(axis=1), kind="stable")]
    light = towards + 0.6 * up + 0.4 * right
    light /= np.linalg.norm(light)
    cosine = (normals[order] @ light) / length[order]
    return order, np.clip(cosine if cull else np.abs(cosine), 0.0, 1.0)
