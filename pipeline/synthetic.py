"""The embedded default dataset: deterministic procedural families of closed triangle meshes.

No downloads: every shape is generated from an icosphere by a smooth map of R^3 that is a
bijection onto its image, so each output is a closed, genus-0, edge-manifold, watertight
mesh without self-intersections, with outward-oriented faces (positive volume).

Families
--------
``blobs``
    Star-shaped solids: each unit direction ``u`` of the icosphere is pushed out to the
    surface of a superquadric (three semi-axes, two squareness exponents), modulated by a
    few low-frequency Gaussian bumps (radius stays > 0, so the radial map is injective), and
    then deformed slice by slice along ``y`` by a taper (positive per-slice scale), a twist
    (per-slice rotation) and a bend (per-slice translation).  Each of those slice maps is
    a bijection of R^3 with positive Jacobian, hence the embedding and orientation survive.
``primitives``
    Tapered superquadrics with widely varying proportions (semi-axes 0.25-1.25, squareness
    from boxy to pinched): rods, slabs, boxes, spindles and spheres.  Few parameters and large
    differences between shapes, so a small model learns the family in minutes (the demo).
``vases``
    Surfaces of revolution about ``y`` with an elliptic cross-section: the icosphere's
    height ``s = u_y`` stays monotone, and the horizontal radius ``sqrt(1 - s^2)`` is
    reshaped by a cap-squareness exponent and multiplied by a positive profile made of a
    few sine harmonics (belly, neck, lip), then leaned by a bend.

Shape ``i`` of family ``name`` with seed ``seed`` depends only on ``(name, seed, i)``: its
parameters come from ``numpy.random.default_rng([seed, family_index, i])``, so the first
10 shapes of ``count=20`` are the shapes of ``count=10``.

Units are arbitrary (shapes span roughly [-1.5, 1.5]); normalisation happens later in
``pipeline.geometry.normalize``.
"""

from __future__ import annotations

import functools
import hashlib
from dataclasses import dataclass, field

import numpy as np
import trimesh

SYNTHETIC_FAMILIES = ("blobs", "vases", "primitives")

_N_BUMPS = 3
_N_HARMONICS = 3


@dataclass(frozen=True, eq=False)
class SyntheticShape:
    """One generated mesh.

    Attributes:
        shape_id: ``"{family}_{index:04d}"``, e.g. ``"blobs_0003"``.
        vertices: (V, 3) float64, read-only.
        faces: (F, 3) int64 vertex indices, outward (counter-clockwise seen from outside), read-only.
        params: the continuous parameters that produced the shape (name -> value).
    """

    shape_id: str
    vertices: np.ndarray
    faces: np.ndarray
    params: dict[str, float] = field(default_factory=dict)


def synthetic_shapes(name: str, count: int, seed: int = 0, subdivisions: int = 3) -> list[SyntheticShape]:
    """Generate the first ``count`` shapes of family ``name``.

    Args:
        name: one of ``SYNTHETIC_FAMILIES``.
        count: number of shapes (>= 0).
        seed: non-negative dataset seed.
        subdivisions: icosphere subdivision level (3 -> 642 vertices / 1280 faces,
            4 -> 2562 / 5120); every shape of a call shares the same connectivity.

    Raises:
        ValueError: unknown family, negative count/seed, or subdivisions outside [1, 6].
    """
    family = _family_index(name)
    if count < 0:
        raise ValueError(f"count must be >= 0, got {count}")
    if seed < 0:
        raise ValueError(f"seed must be >= 0 (numpy seed sequences take non-negative integers), got {seed}")
    if not 1 <= subdivisions <= 6:
        raise ValueError(f"subdivisions must be in [1, 6], got {subdivisions}")
    directions, faces = _unit_sphere(subdivisions)
    return [_make_shape(name, family, seed, i, directions, faces) for i in range(count)]


def synthetic_source_key(name: str, seed: int, i: int) -> str:
    """Stable pseudo 'source path' of shape ``i``, e.g. ``"synthetic:blobs/seed0/0003"``."""
    _family_index(name)
    return f"synthetic:{name}/seed{seed}/{i:04d}"


def shape_sha256(vertices: np.ndarray, faces: np.ndarray) -> str:
    """sha256 hex digest of a mesh's arrays (float64 vertices, int64 faces, little-endian, C order).

    The array shapes are hashed too, so a (V, 3) array cannot collide with its reshaping.
    """
    v = np.ascontiguousarray(vertices, dtype="<f8")
    f = np.ascontiguousarray(faces, dtype="<i8")
    digest = hashlib.sha256()
    digest.update(f"v{v.shape}f{f.shape}".encode())
    digest.update(v.tobytes())
    digest.update(f.tobytes())
    return digest.hexdigest()


def _family_index(name: str) -> int:
    if name not in SYNTHETIC_FAMILIES:
        raise ValueError(f"unknown synthetic family {name!r}; available families: {', '.join(SYNTHETIC_FAMILIES)}")
    return SYNTHETIC_FAMILIES.index(name)


@functools.lru_cache(maxsize=8)
def _unit_sphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    """Icosphere unit directions (V, 3) float64 and outward faces (F, 3) int64, both read-only."""
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    directions = np.asarray(sphere.vertices, dtype=np.float64)
    directions = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    faces = np.asarray(sphere.faces, dtype=np.int64)
    directions.setflags(write=False)
    faces.setflags(write=False)
    return directions, faces


def _make_shape(name: str, family: int, seed: int, i: int, directions: np.ndarray, faces: np.ndarray) -> SyntheticShape:
    rng = np.random.default_rng([seed, family, i])
    if name == "blobs":
        params = _blob_params(rng)
        vertices = _blob_vertices(directions, params)
    elif name == "primitives":
        params = _primitive_params(rng)
        vertices = _primitive_vertices(directions, params)
    else:
        params = _vase_params(rng)
        vertices = _vase_vertices(directions, params)
    faces = np.array(faces, dtype=np.int64)
    if _signed_volume(vertices, faces) < 0:  # the maps preserve orientation; this is a safety net
        faces = faces[:, ::-1].copy()
    vertices.setflags(write=False)
    faces.setflags(write=False)
    return SyntheticShape(shape_id=f"{name}_{i:04d}", vertices=vertices, faces=faces, params=params)


# ----------------------------------------------------------------------------- blobs


def _blob_params(rng: np.random.Generator) -> dict[str, float]:
    p = {
        "axis_x": rng.uniform(0.6, 1.4),
        "axis_y": rng.uniform(0.6, 1.4),
        "axis_z": rng.uniform(0.6, 1.4),
        # squareness: < 1 boxy, 1 ellipsoidal, > 1 pinched (octahedron-like at 2)
        "exp_ns": rng.uniform(0.35, 1.6),
        "exp_ew": rng.uniform(0.35, 1.6),
        "taper": rng.uniform(-0.45, 0.45),
        "twist": rng.uniform(-np.pi / 2, np.pi / 2),
        "bend": rng.uniform(-0.35, 0.35),
    }
    for k in range(_N_BUMPS):
        theta = np.arccos(rng.uniform(-1.0, 1.0))
        phi = rng.uniform(0.0, 2 * np.pi)
        p[f"bump{k}_theta"] = theta
        p[f"bump{k}_phi"] = phi
        p[f"bump{k}_amp"] = rng.uniform(-0.12, 0.25)
        p[f"bump{k}_width"] = rng.uniform(0.3, 0.7)
    return {key: float(value) for key, value in p.items()}


def _blob_vertices(u: np.ndarray, p: dict[str, float]) -> np.ndarray:
    """Map unit directions u (V, 3) to blob surface points (V, 3)."""
    radius = _superquadric_radius(u, (p["axis_x"], p["axis_y"], p["axis_z"]), p["exp_ns"], p["exp_ew"])
    radius = radius * _bump_factor(u, p)
    x = u * radius[:, None]
    return _slice_deform(x, p["taper"], p["twist"], p["bend"])


def _superquadric_radius(u: np.ndarray, axes: tuple[float, float, float], e_ns: float, e_ew: float) -> np.ndarray:
    """Distance (V,) along each unit direction to the superquadric surface F = 1.

    F(x) = (|x/a|^(2/e_ew) + |z/c|^(2/e_ew))^(e_ew/e_ns) + |y/b|^(2/e_ns) with y the polar
    axis; F is homogeneous of degree 2/e_ns, so the ray t*u meets F = 1 at t = F(u)^(-e_ns/2).
    """
    a, b, c = axes
    ax, ay, az = np.abs(u[:, 0]) / a, np.abs(u[:, 1]) / b, np.abs(u[:, 2]) / c
    horizontal = (ax ** (2 / e_ew) + az ** (2 / e_ew)) ** (e_ew / e_ns)
    f = horizontal + ay ** (2 / e_ns)
    return f ** (-e_ns / 2)


def _bump_factor(u: np.ndarray, p: dict[str, float]) -> np.ndarray:
    """Multiplicative radial modulation (V,), always >= 0.64 so the radial map stays injective."""
    factor = np.ones(len(u))
    for k in range(_N_BUMPS):
        theta, phi = p[f"bump{k}_theta"], p[f"bump{k}_phi"]
        centre = np.array([np.sin(theta) * np.cos(phi), np.cos(theta), np.sin(theta) * np.sin(phi)])
        # (1 - cos) is half the squared chord length: a Gaussian in chord distance
        factor += p[f"bump{k}_amp"] * np.exp(-(1.0 - u @ centre) / p[f"bump{k}_width"] ** 2)
    return factor


def _slice_deform(x: np.ndarray, taper: float, twist: float, bend: float) -> np.ndarray:
    """Taper, twist and bend each horizontal slice y = const (a bijection of R^3).

    taper scales (x, z) by 1 + taper * t, twist rotates them by twist * t and bend shifts x by
    bend * t^2, where t = y / max|y| in [-1, 1]; |taper| < 1 keeps the scale positive.
    """
    y = x[:, 1]
    t = y / np.max(np.abs(y))
    scale = 1.0 + taper * t
    angle = twist * t
    cos, sin = np.cos(angle), np.sin(angle)
    px, pz = x[:, 0] * scale, x[:, 2] * scale
    out = np.empty_like(x)
    out[:, 0] = cos * px - sin * pz + bend * t**2
    out[:, 1] = y
    out[:, 2] = sin * px + cos * pz
    return out


# ----------------------------------------------------------------------------- primitives


def _primitive_params(rng: np.random.Generator) -> dict[str, float]:
    p = {
        # wide proportions: rods, slabs, cubes and spheres after normalisation
        "axis_x": rng.uniform(0.25, 1.25),
        "axis_y": rng.uniform(0.25, 1.25),
        "axis_z": rng.uniform(0.25, 1.25),
        "exp_ns": rng.uniform(0.3, 1.3),
        "exp_ew": rng.uniform(0.3, 1.3),
        "taper": rng.uniform(-0.6, 0.6),
    }
    return {key: float(value) for key, value in p.items()}


def _primitive_vertices(u: np.ndarray, p: dict[str, float]) -> np.ndarray:
    """Map unit directions u (V, 3) to the surface of a tapered superquadric (V, 3)."""
    radius = _superquadric_radius(u, (p["axis_x"], p["axis_y"], p["axis_z"]), p["exp_ns"], p["exp_ew"])
    return _slice_deform(u * radius[:, None], p["taper"], 0.0, 0.0)


# ----------------------------------------------------------------------------- vases


def _vase_params(rng: np.random.Generator) -> dict[str, float]:
    p = {
        "height": rng.uniform(0.9, 1.6),
        "radius": rng.uniform(0.5, 1.0),
        "ellipticity": rng.uniform(0.75, 1.0),
        # < 1 flattens the base and the lip towards discs
        "cap_exp": rng.uniform(0.25, 1.0),
        "bend": rng.uniform(-0.25, 0.25),
    }
    for k in range(_N_HARMONICS):
        p[f"harmonic{k + 1}_amp"] = rng.uniform(-0.4, 0.4) / (k + 1)
        p[f"harmonic{k + 1}_phase"] = rng.uniform(0.0, 2 * np.pi)
    return {key: float(value) for key, value in p.items()}


def _vase_profile(s: np.ndarray, p: dict[str, float]) -> np.ndarray:
    """Positive radius multiplier (V,) along the height s in [-1, 1].

    Harmonic amplitudes sum to at most 0.4 * (1 + 1/2 + 1/3) = 0.73 < 1, so the profile is
    at least 0.27 times the base radius.
    """
    t = (s + 1.0) / 2.0
    profile = np.ones_like(s)
    for k in range(1, _N_HARMONICS + 1):
        profile += p[f"harmonic{k}_amp"] * np.sin(k * np.pi * t + p[f"harmonic{k}_phase"])
    return profile


def _vase_vertices(u: np.ndarray, p: dict[str, float]) -> np.ndarray:
    """Map unit directions u (V, 3) to vase surface points (V, 3)."""
    s = u[:, 1]
    horizontal = np.sqrt(np.clip(1.0 - s**2, 0.0, None))
    # unit horizontal direction; at the poles horizontal = 0 and the direction is irrelevant
    direction = u[:, [0, 2]] / np.maximum(horizontal, 1e-12)[:, None]
    rho = horizontal ** p["cap_exp"] * p["radius"] * _vase_profile(s, p)
    out = np.empty_like(u)
    out[:, 0] = direction[:, 0] * rho + p["bend"] * s**2
    out[:, 1] = p["height"] * s
    out[:, 2] = direction[:, 1] * rho * p["ellipticity"]
    return out


def _signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    tri = vertices[faces]
    return float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0)
