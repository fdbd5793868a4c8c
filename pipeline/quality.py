"""Mesh quality of DDK outputs and samples: topology kept, flips, self-intersections, triangle shape,
fit to the target, and (for faces, whose topology matches the targets) per-vertex error."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .geometry.surface import face_areas, point_chamfer as chamfer, vertex_normals
from .io.meshes import mesh_topology, self_intersecting_faces


def face_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(F, 3) unit face normals (zero for degenerate faces)."""
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, length, out=np.zeros_like(n), where=length > 0)


def _split_by_normal(d: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lengths (V,) of the parts of the vectors d (V, 3) along the unit normals (V, 3) and across
    them (in the tangent plane)."""
    along_normal = np.einsum("ij,ij->i", d, normals)
    return np.abs(along_normal), np.linalg.norm(d - along_normal[:, None] * normals, axis=1)


# Beyond this many target sample spacings (median nearest-neighbour distances) a face is off the
# target. A point of a surface has no i.i.d. sample within n spacings with probability 2^-(n^2):
# 3 would count 0.2% of a surface against its own samples, 4 counts 0.002%.
OFF_TARGET_SPACINGS = 4.0


def off_target_faces(v: np.ndarray, f: np.ndarray, target_points: np.ndarray,
                     spacings: float = OFF_TARGET_SPACINGS) -> np.ndarray:
    """(F,) bool: the faces of (v (V, 3), f (F, 3)) whose centre lies farther from the nearest
    target point (M, 3) than `spacings` times the targets' median nearest-neighbour spacing:
    membranes spanning a gap between limbs and sheets bridging a cavity, near no part of the target."""
    tree = cKDTree(target_points)
    spacing = float(np.median(tree.query(target_points, 2)[0][:, 1]))
    distance, _ = tree.query(v[f].mean(axis=1))
    return distance > spacings * spacing


def off_target_area_fraction(v: np.ndarray, f: np.ndarray, target_points: np.ndarray,
                             spacings: float = OFF_TARGET_SPACINGS) -> float:
    """Share of the surface area in the `off_target_faces`. Area-weighted because such faces are
    stretched: they are few, and large."""
    area = face_areas(v, f)
    return float(area[off_target_faces(v, f, target_points, spacings)].sum() / max(area.sum(), 1e-300))


def face_target_cosines(v: np.ndarray, f: np.ndarray, target_points: np.ndarray,
                        target_normals: np.ndarray) -> np.ndarray:
    """(F,) cosine between each face's normal and the normal of the target point (M, 3) nearest
    its centre; below 0 the face is inverted (turned against the target)."""
    _, nearest = cKDTree(target_points).query(v[f].mean(axis=1))
    return np.sum(face_normals(v, f) * target_normals[nearest], axis=1)


def flipped_fraction(v: np.ndarray, f: np.ndarray, v_ref: np.ndarray) -> float:
    """Fraction of faces whose normal points against the same face's normal in v_ref."""
    return float((np.sum(face_normals(v, f) * face_normals(v_ref, f), axis=1) < 0).mean())


def triangle_quality(v: np.ndarray, f: np.ndarray) -> dict[str, float]:
    """Minimum angles (degrees) and aspect ratios (circumradius / (2 inradius); 1 = equilateral)."""
    a = np.linalg.norm(v[f[:, 1]] - v[f[:, 2]], axis=1)
    b = np.linalg.norm(v[f[:, 0]] - v[f[:, 2]], axis=1)
    c = np.linalg.norm(v[f[:, 0]] - v[f[:, 1]], axis=1)
    cos = np.clip(np.stack([(b**2 + c**2 - a**2) / (2 * b * c), (a**2 + c**2 - b**2) / (2 * a * c),
                            (a**2 + b**2 - c**2) / (2 * a * b)]), -1, 1)
    min_angle = np.degrees(np.arccos(cos)).min(0)
    s = (a + b + c) / 2
    area = np.sqrt(np.maximum(s * (s - a) * (s - b) * (s - c), 0))
    with np.errstate(divide="ignore", invalid="ignore"):
        aspect = (a * b * c / (4 * area)) / (2 * area / s)
    aspect = np.where(np.isfinite(aspect), aspect, np.inf)
    return {"min_angle_min": float(min_angle.min()), "min_angle_p5": float(np.percentile(min_angle, 5)),
            "min_angle_mean": float(min_angle.mean()), "aspect_mean": float(np.mean(aspect[np.isfinite(aspect)])),
            "aspect_p95": float(np.percentile(aspect, 95)), "aspect_max": float(aspect.max())}


def mesh_quality(v: np.ndarray, f: np.ndarray, template: np.ndarray, target_points: np.ndarray | None = None,
                 target_normals: np.ndarray | None = None, true_vertices: np.ndarray | None = None,
                 regions: dict[str, np.ndarray] | None = None) -> dict:
    """Quality report of one mesh output v (V, 3) with the template's faces f and vertices template.

    With target_points/normals: chamfer (mean-reduced, both directions), normal consistency
    (mean |cos| between face normals and the normals of the nearest target points) and
    `inverted_fraction`, the faces whose normal points against that target normal: folds, where
    the surface turned inside out.  `flipped_fraction` compares with the template's own face
    instead, so on a sphere deformed into a shape with protrusions it also counts faces that
    rotated intact around a leg or a horn; `inverted_fraction` does not.  `off_target_area_fraction`
    is the share of the area far from every target point: membranes (see that function). With
    true_vertices (same topology): per-vertex error (mean, p95, in the data's units), the mean
    true displacement, their ratio `error_to_displacement` (1 = no better than not moving), and
    per vertex subset of `regions` ({"mouth": indices, ...}) `<name>_error_mean` and
    `<name>_error_to_displacement` (the region's mean error over its mean true displacement).
    `flipped_against_truth_fraction`: `flipped_fraction` against the true mesh instead of the
    template, the folds the output adds. Against the template a face also counts as flipped where
    the truth itself turned it over (a face rig's lips roll inward: the shared combinations turn
    up to 3.4% of their faces against the neutral); `true_flipped_fraction` is the truth's own
    `flipped_fraction`, the figure to read the output's against.

    The error split by direction (also over the mean true displacement):
    `error_across_to_displacement`, its part along the true mesh's vertex normals (off the
    surface), and `error_along_to_displacement`, the rest (sliding along the surface, which
    unordered surface samples do not show). `normal_only_error_to_displacement` is what a
    kernel scores that moves every vertex by exactly the part of its true motion along the
    template's vertex normal and not at all along the surface: the share of the motion that lies
    along the surface. These three are over the vertices that some face uses (the others have no
    normal), against those vertices' mean true displacement.
    """
    topo = mesh_topology(v, f)
    ref = mesh_topology(template, f)
    out = {
        "edge_manifold": topo["is_edge_manifold"], "watertight": topo["is_watertight"],
        "euler": topo["euler_number"], "euler_unchanged": topo["euler_number"] == ref["euler_number"],
        "flipped_fraction": flipped_fraction(v, f, template),
        "self_intersecting_faces": self_intersecting_faces(v, f),
        **triangle_quality(v, f),
    }
    if target_points is not None:
        out["chamfer"] = chamfer(v, target_points)
        if target_normals is not None:
            cos = face_target_cosines(v, f, target_points, target_normals)
            out["normal_consistency"] = float(np.abs(cos).mean())
            out["inverted_fraction"] = float((cos < 0).mean())
        out["off_target_area_fraction"] = off_target_area_fraction(v, f, target_points)
    if true_vertices is not None:
        err = np.linalg.norm(v - true_vertices, axis=1)
        moved = np.linalg.norm(true_vertices - template, axis=1)
        scale = max(moved.mean(), 1e-12)
        true_normals, template_normals = vertex_normals(true_vertices, f), vertex_normals(template, f)
        # a vertex no face uses has no normal to split by: the split is over the others
        has_normal = (np.abs(true_normals).sum(axis=1) > 0) & (np.abs(template_normals).sum(axis=1) > 0)
        split = dict.fromkeys(("error_across_to_displacement", "error_along_to_displacement",
                               "normal_only_error_to_displacement"), float("nan"))
        if has_normal.any():
            split_scale = max(moved[has_normal].mean(), 1e-12)
            across, along = _split_by_normal((v - true_vertices)[has_normal], true_normals[has_normal])
            _, motion_along = _split_by_normal((true_vertices - template)[has_normal], template_normals[has_normal])
            split = {"error_across_to_displacement": float(across.mean() / split_scale),
                     "error_along_to_displacement": float(along.mean() / split_scale),
                     "normal_only_error_to_displacement": float(motion_along.mean() / split_scale)}
        out.update({"vertex_error_mean": float(err.mean()), "vertex_error_p95": float(np.percentile(err, 95)),
                    "true_displacement_mean": float(moved.mean()),
                    "flipped_against_truth_fraction": flipped_fraction(v, f, true_vertices),
                    "true_flipped_fraction": flipped_fraction(true_vertices, f, template),
                    "error_to_displacement": float(err.mean() / scale), **split})
        for name, idx in (regions or {}).items():
            if len(idx):
                out[f"{name}_error_mean"] = float(err[idx].mean())
                out[f"{name}_error_to_displacement"] = float(err[idx].mean() / max(moved[idx].mean(), 1e-12))
    return out


def target_reference(vertices: np.ndarray, faces: np.ndarray, target_points: np.ndarray, n_points: int,
                     seed: int = 0) -> dict:
    """What the target mesh itself scores, the yardstick of a DDK output on it.

    `target_self_intersecting_faces`: the target's own self-intersecting faces (a scanned or
    modelled mesh may have some; an output is not asked to have fewer). `chamfer_floor`: the
    chamfer (as in :func:`mesh_quality`) of ``n_points`` fresh surface samples of the target
    (seeded) against ``target_points``: what a perfect fit with the output's vertex count scores,
    since its vertices are a sample of the surface, not the stored one.
    """
    from .geometry.surface import sample_surface

    fresh, _ = sample_surface(np.asarray(vertices, np.float64), np.asarray(faces, np.int64), n_points, seed)
    return {"target_self_intersecting_faces": self_intersecting_faces(vertices, faces),
            "chamfer_floor": chamfer(fresh, target_points)}


def path_to_displacement(frames: np.ndarray) -> float:
    """How straight the vertices travel: (K, V, 3) frames (t = 0 first) -> the summed per-vertex
    path length over the summed straight-line displacement from t = T to t = 0 (1 = every vertex
    on a straight line at monotone pace; larger = detours and back-and-forth).  Sums, not a mean
    of ratios, so vertices that barely move cannot dominate."""
    frames = np.asarray(frames, np.float64)
    path = np.linalg.norm(np.diff(frames, axis=0), axis=-1).sum()
    straight = np.linalg.norm(frames[0] - frames[-1], axis=-1).sum()
    return float(path / max(straight, 1e-12))
