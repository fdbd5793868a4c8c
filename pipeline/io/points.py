"""Point-cloud input: .npy arrays, PLY point clouds and whitespace/comma separated text.

Accepted layouts:

* ``.npy``: an (N, 3) array of xyz, or (N, 6) of xyz + normals (columns 3-5 must be
  non-zero vectors; they are rescaled to unit length).
* ``.ply``: a point cloud (vertices, no faces), ASCII or binary; normals are read from
  ``nx ny nz`` vertex properties when present.  A PLY with faces is a mesh: use
  ``pipeline.io.meshes.load_mesh``.
* ``.pts`` / ``.txt`` / ``.xyz``: one point per line, columns separated by whitespace or
  commas, ``#`` comments allowed, optionally a first line holding only the point count.
  Columns 0-2 are xyz; when there are at least 6 columns and columns 3-5 are unit vectors
  (|n| within 1e-2 of 1) they are taken as normals, otherwise (e.g. RGB) they are ignored.

Coordinates keep the file's units.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from pipeline.io.meshes import InputError, check_input_file

POINT_SUFFIXES = (".npy", ".ply", ".pts", ".txt", ".xyz")
MIN_POINTS = 16

_UNIT_TOLERANCE = 1e-2


def load_points(path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Load a point cloud.

    Returns:
        points (N, 3) float32 and unit normals (N, 3) float32, or None when the file has none.

    Raises:
        InputError: missing, empty, unreadable or wrongly shaped file, NaN/inf values,
            fewer than ``MIN_POINTS`` points, or a PLY that is a mesh.
    """
    path = Path(path)
    check_input_file(path, POINT_SUFFIXES, "point-cloud")
    suffix = path.suffix.lower()
    if suffix == ".npy":
        points, normals = _load_npy(path)
    elif suffix == ".ply":
        points, normals = _load_ply(path)
    else:
        points, normals = _load_text(path)
    return _validated(path, points, normals)


def ply_has_faces(path: str | Path) -> bool:
    """True when a PLY header declares a non-empty face element (the file is a mesh, not a point cloud)."""
    with open(path, "rb") as handle:
        for raw in iter(handle.readline, b""):
            line = raw.decode("ascii", errors="replace").strip()
            if line == "end_header":
                break
            tokens = line.split()
            if len(tokens) == 3 and tokens[0] == "element" and tokens[1] == "face":
                return tokens[2].isdigit() and int(tokens[2]) > 0
    return False


def _load_npy(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    try:
        array = np.load(path, allow_pickle=False)
    except Exception as error:  # ValueError, EOFError, OSError, UnpicklingError depending on the damage
        raise InputError(path, f"not a readable .npy array: {error}", "save it with numpy.save") from None
    if not np.issubdtype(array.dtype, np.number) or array.ndim != 2 or array.shape[1] not in (3, 6):
        raise InputError(path, f"expected an (N, 3) or (N, 6) numeric array, got {array.dtype} {array.shape}",
                         "store xyz (or xyz + normals) as one row per point")
    array = array.astype(np.float64)
    normals = array[:, 3:6] if array.shape[1] == 6 else None
    return array[:, :3], normals


def _load_ply(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    try:
        has_faces = ply_has_faces(path)
        loaded = trimesh.load(str(path), file_type="ply", process=False)
    except Exception as error:  # trimesh raises ValueError/KeyError/IndexError for damaged files
        raise InputError(path, f"not a readable PLY file: {error}", "the file may be truncated; re-export it") from None
    if has_faces or len(getattr(loaded, "faces", ())) > 0:
        raise InputError(path, "this PLY has faces: it is a mesh, not a point cloud",
                         "load it with pipeline.io.meshes.load_mesh, or sample its surface")
    points = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))), dtype=np.float64)
    return points, _ply_normals(loaded)


def _ply_normals(loaded) -> np.ndarray | None:
    raw = getattr(loaded, "metadata", {}).get("_ply_raw", {})
    try:
        data = raw["vertex"]["data"]
        return np.stack([np.asarray(data[name], dtype=np.float64).reshape(-1) for name in ("nx", "ny", "nz")], axis=1)
    except (KeyError, TypeError, ValueError):
        return None


def _load_text(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    try:
        text = path.read_text(encoding="utf-8")
    except (UnicodeDecodeError, OSError) as error:
        raise InputError(path, f"not a readable text point cloud: {error}", "expected one 'x y z' line per point") from None
    rows = [line.split("#", 1)[0].replace(",", " ").split() for line in text.splitlines()]
    rows = [row for row in rows if row]
    if rows and len(rows[0]) == 1 and rows[0][0].isdigit():
        rows = rows[1:]  # .pts header: the point count
    if not rows:
        raise InputError(path, "no points in file", "expected one 'x y z' line per point")
    widths = {len(row) for row in rows}
    if len(widths) != 1 or min(widths) < 3:
        raise InputError(path, f"rows have {sorted(widths)} columns; expected the same number (>= 3) on every line",
                         "write 'x y z' or 'x y z nx ny nz' per line")
    try:
        table = np.array(rows, dtype=np.float64)
    except ValueError as error:
        raise InputError(path, f"non-numeric value: {error}", "write 'x y z' or 'x y z nx ny nz' per line") from None
    normals = None
    if table.shape[1] >= 6:
        length = np.linalg.norm(table[:, 3:6], axis=1)
        if np.all(np.abs(length - 1.0) < _UNIT_TOLERANCE):
            normals = table[:, 3:6]
    return table[:, :3], normals


def _validated(path: Path, points: np.ndarray, normals: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(path, f"expected (N, 3) points, got shape {points.shape}")
    if len(points) < MIN_POINTS:
        raise InputError(path, f"only {len(points)} points; at least {MIN_POINTS} are needed",
                         "a point cloud this small cannot describe a shape")
    if not np.isfinite(points).all():
        raise InputError(path, f"{int((~np.isfinite(points)).any(axis=1).sum())} points have NaN or inf coordinates",
                         "remove those points")
    if normals is not None:
        if normals.shape != points.shape or not np.isfinite(normals).all():
            raise InputError(path, "normals contain NaN or inf, or do not match the points", "remove the normals or fix them")
        length = np.linalg.norm(normals, axis=1, keepdims=True)
        if not (length > 0).all():
            raise InputError(path, "some normals are zero vectors", "remove the normals or fix them")
        normals = (normals / length).astype(np.float32)
    return points.astype(np.float32), normals
