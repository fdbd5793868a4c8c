"""Mesh input/output, cleaning and decimation (surface sampling and normals: `pipeline.geometry.surface`).

This is the only module that imports ``pymeshlab`` (pinned to 2025.7.post1, whose filter
names are the post-2022.2 ones).  ``trimesh`` (always with ``process=False``, so it never
reorders or merges anything behind our back) answers topology queries.

Facts about pymeshlab 2025.7 that shape this module (checked, not assumed):

* Its sampling filters (``generate_sampling_montecarlo``, ``generate_sampling_poisson_disk``)
  take no seed: they draw from one process-global generator, so a result depends on every
  sampling call made earlier in the process.  ``pipeline.geometry.surface.sample_surface``
  therefore samples with numpy from an explicit seed.
* On load it silently drops vertices with NaN/inf coordinates together with their faces, in
  every format, so ``load_mesh`` re-reads the file with trimesh to detect them.
* A truncated OBJ loads without complaint (OBJ has no header that declares counts): only
  what survives is returned; truncated PLY/STL are reported as errors.
* It reads ``.glb`` (one layer per glTF mesh unless ``load_in_a_single_layer``); trimesh is
  the fallback when it fails on one.

Units: coordinates are returned in the file's own units; areas in those units squared.
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

import numpy as np
import pymeshlab
import trimesh

from ..geometry.surface import face_areas as _face_areas
from ..geometry.untangle import self_intersection_mask

MESH_SUFFIXES = (".obj", ".off", ".ply", ".stl", ".glb")
# faces this small relative to the squared bbox diagonal are rounding noise, not geometry
_NULL_AREA_TOLERANCE = 1e-12


class InputError(ValueError):
    """A user-supplied file cannot be used; the message names the file, the reason and a fix.

    Attributes:
        path: the offending file, as given.
        reason: what is wrong with it.
        hint: how to fix it, or None.
    """

    def __init__(self, path: str | Path, reason: str, hint: str | None = None):
        self.path = str(path)
        self.reason = reason
        self.hint = hint
        message = f"{self.path}: {reason}"
        if hint:
            message += f" (hint: {hint})"
        super().__init__(message)

    def __reduce__(self):
        # keeps the attributes when the error crosses a process boundary (multiprocessing)
        return (type(self), (self.path, self.reason, self.hint))


# ----------------------------------------------------------------------------- loading


def load_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Load a triangle mesh.

    Args:
        path: a file with one of ``MESH_SUFFIXES``; polygons are triangulated, all parts
            of a multi-mesh ``.glb`` are merged.

    Returns:
        vertices (V, 3) float64 and faces (F, 3) int64, as stored (no cleaning; see
        ``clean_mesh``).

    Raises:
        InputError: missing, empty, unsupported, truncated or corrupt file, a file without
            faces (a point cloud), NaN/inf coordinates, or zero total surface area.
    """
    path = Path(path)
    check_input_file(path, MESH_SUFFIXES, "mesh")
    try:
        vertices, faces = _load_with_pymeshlab(path)
    except Exception as error:  # PyMeshLabException, or anything else the loader raises
        if path.suffix.lower() != ".glb":
            raise InputError(path, f"not a readable {_format_name(path)} file: {_pymeshlab_reason(error)}",
                             "the file is truncated, corrupt or not really this format; re-export it") from None
        vertices, faces = _load_with_trimesh(path)
    _check_mesh_arrays(path, vertices, faces)
    return vertices, faces


def check_input_file(path: Path, suffixes: tuple[str, ...], kind: str) -> None:
    """Raise InputError unless ``path`` is an existing, non-empty regular file with one of ``suffixes``."""
    if not path.exists():
        raise InputError(path, "file not found", "check the path and the working directory")
    if not path.is_file():
        raise InputError(path, "not a regular file")
    if path.suffix.lower() not in suffixes:
        raise InputError(path, f"unsupported {kind} format {path.suffix!r}", f"use one of {', '.join(suffixes)}")
    if path.stat().st_size == 0:
        raise InputError(path, "empty file (0 bytes)", "the export or download probably failed; re-create it")
    try:  # an unreadable file would otherwise be reported by the loaders as corrupt
        with path.open("rb") as f:
            f.read(1)
    except PermissionError:
        raise InputError(path, "permission denied", "make it readable for you (chmod u+r)") from None


def _load_with_pymeshlab(path: Path) -> tuple[np.ndarray, np.ndarray]:
    meshset = pymeshlab.MeshSet()
    if path.suffix.lower() == ".glb":
        meshset.load_new_mesh(str(path), load_in_a_single_layer=True)
    else:
        meshset.load_new_mesh(str(path))
    return _current_arrays(meshset)


def _load_with_trimesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    try:
        mesh = trimesh.load(str(path), force="mesh", process=False)
    except Exception as error:  # trimesh raises many types for bad files
        raise InputError(path, f"not a readable glTF binary: {error}", "re-export it, or convert it to .ply/.obj") from None
    return (np.asarray(getattr(mesh, "vertices", np.zeros((0, 3))), dtype=np.float64),
            np.asarray(getattr(mesh, "faces", np.zeros((0, 3))), dtype=np.int64).reshape(-1, 3))


def _pymeshlab_reason(error: Exception) -> str:
    text = str(error)
    details = re.search(r"Error details:\s*(.+)", text)
    if details:
        return details.group(1).strip()
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    return lines[-1] if lines else "unknown pymeshlab error"


def _format_name(path: Path) -> str:
    return path.suffix.lower().lstrip(".").upper()


def _check_mesh_arrays(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    if not np.isfinite(vertices).all() or _file_has_nonfinite_vertices(path):
        raise InputError(path, "vertex coordinates contain NaN or inf", "fix or remove those vertices in the modelling tool")
    if len(faces) == 0:
        hint = "this looks like a point cloud; pass it as points (pipeline.io.points.load_points)"
        raise InputError(path, f"no faces ({len(vertices)} vertices only)", hint)
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise InputError(path, "faces reference vertices that do not exist")
    if _face_areas(vertices, faces).sum() <= _NULL_AREA_TOLERANCE * _bbox_diagonal(vertices) ** 2:
        raise InputError(path, f"zero total surface area (all {len(faces)} faces are degenerate)",
                         "vertices are collinear or coincide; check the export")


def _file_has_nonfinite_vertices(path: Path) -> bool:
    """True when trimesh reads NaN/inf coordinates that pymeshlab would have dropped silently."""
    try:
        loaded = trimesh.load(str(path), force="mesh", process=False)
        raw = np.asarray(loaded.vertices, dtype=np.float64)
    except Exception:  # trimesh cannot parse it: pymeshlab's own arrays were checked already
        return False
    return not np.isfinite(raw).all()


# ----------------------------------------------------------------------------- cleaning


def clean_mesh(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """Remove duplicate/unreferenced vertices, degenerate and duplicate faces; split non-manifold edges.

    Steps, in order (pymeshlab filters unless noted):

    1. ``meshing_remove_duplicate_vertices``: merge vertices with identical coordinates;
       faces that then repeat a vertex are dropped too.
    2. ``meshing_remove_null_faces`` plus a numpy pass: vcg only drops faces of exactly zero
       area, so faces with area <= 1e-12 * (bbox diagonal)^2 (e.g. three collinear vertices
       whose cross product is rounding noise) are dropped as well.
    3. ``meshing_remove_duplicate_faces``: faces on the same three vertices.
    4. ``meshing_remove_unreferenced_vertices``.
    5. ``meshing_repair_non_manifold_edges`` with method 'Split Vertices' (keeps all
       surface area), then unreferenced vertices again (the filter leaves copies behind).

    A clean mesh passes through unchanged (same vertex and face order).

    Args:
        vertices: (V, 3) float; faces: (F, 3) int.

    Returns:
        vertices (V', 3) float64, faces (F', 3) int64 and a report of counts:
        ``duplicate_vertices``, ``faces_degenerated_by_merge``, ``null_faces``,
        ``duplicate_faces``, ``unreferenced_vertices``, ``non_manifold_split_vertices``
        (vertices added by splitting), ``non_manifold_removed_faces``, plus
        ``vertices_in/out`` and ``faces_in/out``.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    meshset = _meshset(vertices, faces)
    report = {"vertices_in": _nv(meshset), "faces_in": _nf(meshset)}
    dv, df = _run_counting(meshset, "meshing_remove_duplicate_vertices")
    report["duplicate_vertices"], report["faces_degenerated_by_merge"] = dv, df
    exact_null = _run_counting(meshset, "meshing_remove_null_faces")[1]
    meshset, numeric_null = _without_tiny_faces(meshset, _bbox_diagonal(vertices))
    report["null_faces"] = exact_null + numeric_null
    report["duplicate_faces"] = _run_counting(meshset, "meshing_remove_duplicate_faces")[1]
    report["unreferenced_vertices"] = _run_counting(meshset, "meshing_remove_unreferenced_vertices")[0]
    nv, nf = _nv(meshset), _nf(meshset)
    meshset.meshing_repair_non_manifold_edges(method="Split Vertices")
    meshset.meshing_remove_unreferenced_vertices()
    report["non_manifold_split_vertices"], report["non_manifold_removed_faces"] = _nv(meshset) - nv, nf - _nf(meshset)
    report["vertices_out"], report["faces_out"] = _nv(meshset), _nf(meshset)
    vertices_out, faces_out = _current_arrays(meshset)
    return vertices_out, faces_out, report


def _run_counting(meshset: pymeshlab.MeshSet, filter_name: str, **params) -> tuple[int, int]:
    """Apply one filter; return (vertices removed, faces removed)."""
    nv, nf = _nv(meshset), _nf(meshset)
    meshset.apply_filter(filter_name, **params)
    return nv - _nv(meshset), nf - _nf(meshset)


def _without_tiny_faces(meshset: pymeshlab.MeshSet, diagonal: float) -> tuple[pymeshlab.MeshSet, int]:
    """Drop faces of area <= 1e-12 * diagonal^2; returns a (possibly new) MeshSet and the count."""
    vertices, faces = _current_arrays(meshset)
    tiny = _face_areas(vertices, faces) <= _NULL_AREA_TOLERANCE * diagonal**2
    if not tiny.any():
        return meshset, 0
    return _meshset(vertices, faces[~tiny]), int(tiny.sum())


def _bbox_diagonal(vertices: np.ndarray) -> float:
    return float(np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0))) if len(vertices) else 0.0


def decimate(vertices: np.ndarray, faces: np.ndarray, max_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """Reduce a mesh to at most ``max_faces`` faces by quadric edge collapse; no-op when F <= max_faces.

    pymeshlab ``meshing_decimation_quadric_edge_collapse`` with preservetopology (no
    genus change or holes), preservenormal (no face flips) and optimal vertex placement.
    A pass can stop short of the target when topology preservation blocks collapses, so a
    few passes with a lower target are made.

    Returns:
        vertices (V', 3) float64, faces (F', 3) int64 (copies of the inputs when no-op).
    """
    if max_faces < 4:
        raise ValueError(f"max_faces must be >= 4 (a tetrahedron), got {max_faces}")
    faces = np.asarray(faces, dtype=np.int64)
    if len(faces) <= max_faces:
        return np.array(vertices, dtype=np.float64), faces.copy()
    meshset = _meshset(vertices, faces)
    target = max_faces
    for _ in range(4):
        meshset.meshing_decimation_quadric_edge_collapse(
            targetfacenum=target, preservetopology=True, preservenormal=True,
            optimalplacement=True, planarquadric=True, autoclean=True)
        if _nf(meshset) <= max_faces:
            break
        target = max(4, target - (_nf(meshset) - max_faces) - 2)
    meshset.meshing_remove_unreferenced_vertices()
    return _current_arrays(meshset)


def mesh_topology(vertices: np.ndarray, faces: np.ndarray) -> dict:
    """Topology summary via trimesh (process=False).

    Returns a dict of plain Python values:
        is_watertight: every edge shared by exactly two faces with consistent winding.
        is_edge_manifold: no edge shared by more than two faces.
        euler_number: V - E + F (trimesh's; counts all V vertices, referenced or not).
        n_boundary_edges: edges used by exactly one face.
        is_winding_consistent: neighbouring faces traverse their shared edge in opposite directions.
        n_components: face-connected components.
        genus: (2 * n_components - euler_number) / 2 when watertight, else None.
        volume: signed enclosed volume (units^3) when watertight, else None; > 0 means outward faces.
    """
    mesh = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64), process=False)
    edge_counts = np.unique(mesh.edges_sorted, axis=0, return_counts=True)[1] if len(mesh.faces) else np.zeros(0, int)
    watertight = bool(mesh.is_watertight)
    n_components = int(mesh.body_count) if len(mesh.faces) else 0
    euler = int(mesh.euler_number)
    return {
        "is_watertight": watertight,
        "is_edge_manifold": bool(np.all(edge_counts <= 2)),
        "euler_number": euler,
        "n_boundary_edges": int(np.sum(edge_counts == 1)),
        "is_winding_consistent": bool(mesh.is_winding_consistent),
        "n_components": n_components,
        "genus": (2 * n_components - euler) // 2 if watertight else None,
        "volume": float(mesh.volume) if watertight else None,
    }


# ----------------------------------------------------------------------------- writing


def write_obj(path: str | Path, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray | None = None) -> Path:
    """Write a Wavefront OBJ; with (V, 3) per-vertex ``normals`` also ``vn`` lines and ``f a//a`` faces.

    Coordinates are written with 17 significant digits, so float64 values round-trip exactly.
    """
    path = _prepare(path)
    vertices = np.asarray(vertices, dtype=np.float64)
    faces1 = np.asarray(faces, dtype=np.int64) + 1
    with open(path, "w", encoding="ascii", newline="\n") as handle:
        handle.write(f"# {len(vertices)} vertices, {len(faces1)} faces\n")
        np.savetxt(handle, vertices, fmt="v %.17g %.17g %.17g")
        if normals is None:
            np.savetxt(handle, faces1, fmt="f %d %d %d")
        else:
            np.savetxt(handle, np.asarray(normals, dtype=np.float64), fmt="vn %.9g %.9g %.9g")
            np.savetxt(handle, np.repeat(faces1, 2, axis=1), fmt="f %d//%d %d//%d %d//%d")
    return path


def write_ply_points(path: str | Path, points: np.ndarray, normals: np.ndarray | None = None) -> Path:
    """Write a binary little-endian PLY point cloud: float32 x y z (and nx ny nz), no faces."""
    points = np.asarray(points, dtype="<f4")
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    record = np.empty(len(points), dtype=fields)
    record["x"], record["y"], record["z"] = points.T
    if normals is not None:
        record["nx"], record["ny"], record["nz"] = np.asarray(normals, dtype="<f4").T
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(points)}"]
    header += [f"property float {name}" for name, _ in fields]
    path = _prepare(path)
    with open(path, "wb") as handle:
        handle.write(("\n".join(header + ["end_header"]) + "\n").encode("ascii"))
        handle.write(record.tobytes())
    return path


def write_ply_mesh(path: str | Path, vertices: np.ndarray, faces: np.ndarray) -> Path:
    """Write a binary little-endian PLY triangle mesh: double x y z, uchar-counted int indices."""
    vertices = np.ascontiguousarray(vertices, dtype="<f8")
    faces = np.asarray(faces, dtype=np.int64)
    face_record = np.empty(len(faces), dtype=[("count", "u1"), ("index", "<i4", (3,))])
    face_record["count"] = 3
    face_record["index"] = faces
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(vertices)}",
              "property double x", "property double y", "property double z",
              f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    path = _prepare(path)
    with open(path, "wb") as handle:
        handle.write(("\n".join(header) + "\n").encode("ascii"))
        handle.write(vertices.tobytes())
        handle.write(face_record.tobytes())
    return path


def file_sha256(path: str | Path) -> str:
    """sha256 hex digest of a file's bytes (read in 1 MiB chunks)."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


# ----------------------------------------------------------------------------- helpers


def _prepare(path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def _meshset(vertices: np.ndarray, faces: np.ndarray) -> pymeshlab.MeshSet:
    meshset = pymeshlab.MeshSet()
    meshset.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(vertices, dtype=np.float64),
                                    face_matrix=np.asarray(faces, dtype=np.int32)))
    return meshset


def _current_arrays(meshset: pymeshlab.MeshSet) -> tuple[np.ndarray, np.ndarray]:
    mesh = meshset.current_mesh()
    vertices = np.array(mesh.vertex_matrix(), dtype=np.float64)
    faces = np.array(mesh.face_matrix(), dtype=np.int64).reshape(-1, 3)
    return vertices, faces


def _nv(meshset: pymeshlab.MeshSet) -> int:
    return int(meshset.current_mesh().vertex_number())


def _nf(meshset: pymeshlab.MeshSet) -> int:
    return int(meshset.current_mesh().face_number())


def self_intersecting_faces(vertices: np.ndarray, faces: np.ndarray) -> int:
    """Number of faces that intersect another face of the same mesh (pymeshlab's per-face test)."""
    return int(self_intersection_mask(vertices, faces).sum())
