"""Per-shape normalisation conventions (numpy only).

Every convention is a translation followed by a uniform scale, ``v_norm = (v - center) / scale``,
so it can be undone exactly with ``denormalize_vertices``.

``unit_bbox`` (the default, and the convention of the shared point clouds)
    ``center`` = centre of the axis-aligned bounding box, ``scale`` = its longest side.
    The shape fits in [-0.5, 0.5]^3 and its longest side is exactly 1.
``unit_sphere``
    ``center`` = centre of the axis-aligned bounding box, ``scale`` = largest distance of a
    vertex from that centre.  The shape fits in the unit ball and touches its boundary.
    (PointFlow/DPM3D-style loaders centre point clouds at their *mean*; for mesh vertices
    the mean is biased towards densely tessellated regions, so the bbox centre is used.)
``none``
    ``center`` = 0, ``scale`` = 1.
"""

from __future__ import annotations

import numpy as np

from data_specs.spec import NORMALIZATIONS as CONVENTIONS



def normalize_vertices(v: np.ndarray, convention: str = "unit_bbox") -> tuple[np.ndarray, np.ndarray, float]:
    """Normalise one shape.

    Args:
        v: (V, 3) vertex or point coordinates (any float dtype; V >= 1).
        convention: one of ``CONVENTIONS`` (see the module docstring).

    Returns:
        ``(v_norm, center, scale)``: v_norm (V, 3) float64 = (v - center) / scale,
        center (3,) float64 in input units, scale a positive float in input units.

    Raises:
        ValueError: unknown convention, wrong shape, non-finite coordinates, or a degenerate
            shape whose scale is 0 (e.g. all vertices identical).
    """
    v = _as_points(v)
    if convention == "none":
        center, scale = np.zeros(3), 1.0
    elif convention == "unit_bbox":
        lo, hi = v.min(axis=0), v.max(axis=0)
        center = (lo + hi) / 2.0
        scale = float(np.max(hi - lo))
    elif convention == "unit_sphere":
        lo, hi = v.min(axis=0), v.max(axis=0)
        center = (lo + hi) / 2.0
        scale = float(np.max(np.linalg.norm(v - center, axis=1)))
    else:
        raise ValueError(f"unknown normalisation convention {convention!r}; expected one of {', '.join(CONVENTIONS)}")
    if not scale > 0.0:
        raise ValueError(f"degenerate shape for {convention!r} normalisation: scale is {scale:g} (all {len(v)} vertices coincide)")
    return (v - center) / scale, center, scale


def denormalize_vertices(v_norm: np.ndarray, center: np.ndarray, scale: float) -> np.ndarray:
    """Inverse of ``normalize_vertices``: (V, 3) normalised -> (V, 3) float64 in input units."""
    return _as_points(v_norm) * float(scale) + np.asarray(center, dtype=np.float64).reshape(3)


def _as_points(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise ValueError(f"expected a non-empty (V, 3) array, got shape {v.shape}")
    if not np.isfinite(v).all():
        raise ValueError("coordinates contain NaN or inf")
    return v
