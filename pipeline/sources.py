"""Finding a spec's inputs: synthetic shapes, a folder/glob of meshes, or a folder of point clouds.

A `Source` is one input shape before normalisation; loading is deferred (`load()`) so that a
bad file is reported by the normalise stage with its name and skipped.
"""

from __future__ import annotations

import glob
import hashlib
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from data_specs import SPLITS, Spec

from .io.meshes import MESH_SUFFIXES, InputError, file_sha256, load_mesh
from .io.points import POINT_SUFFIXES, load_points
from .synthetic import shape_sha256, synthetic_shapes, synthetic_source_key


@dataclass(frozen=True)
class Loaded:
    """A loaded input: a mesh (faces (F, 3)) or a point cloud (faces None, normals maybe)."""

    vertices: np.ndarray  # (V, 3) float64, file units
    faces: np.ndarray | None  # (F, 3) int64
    normals: np.ndarray | None  # (V, 3) for point clouds that carry them
    sha256: str


@dataclass(frozen=True)
class Source:
    shape_id: str
    path: str  # a file path or a synthetic key
    split: str | None  # from the source's layout or split file, else None (hashed later)
    load: Callable[[], Loaded]


def discover_sources(spec: Spec) -> list[Source]:
    """All inputs named by [source] (sorted, deterministic), capped by source.count when > 0."""
    src = spec.source
    if src.is_synthetic:
        name = src.path.split(":", 1)[1]
        count = src.count or 64
        shapes = synthetic_shapes(name, count, seed=spec.experiment.seed)
        return [
            Source(s.shape_id, synthetic_source_key(name, spec.experiment.seed, i), None,
                   (lambda s=s: Loaded(s.vertices, s.faces, None, shape_sha256(s.vertices, s.faces))))
            for i, s in enumerate(shapes)
        ]
    files = _list_files(src.path, spec)
    template_path = Path(spec.template.path).resolve() if spec.template.kind == "given" and spec.template.path else None
    files = [f for f in files if f.resolve() != template_path]
    if src.count:
        files = files[: src.count]
    splits = _split_file(spec)
    sources = []
    for f in files:
        shape_id = _shape_id(f, src.path)
        split = splits.get(shape_id) or splits.get(f.stem) or (f.parent.name if f.parent.name in SPLITS else None)
        sources.append(Source(shape_id, str(f), split, (lambda f=f: _load_file(f))))
    return sources


def _list_files(pattern: str, spec: Spec) -> list[Path]:
    suffixes = POINT_SUFFIXES + MESH_SUFFIXES
    p = Path(pattern)
    if p.is_dir():
        files = [f for f in sorted(p.rglob("*")) if f.is_file() and f.suffix.lower() in suffixes]
    elif any(ch in pattern for ch in "*?["):
        files = [Path(f) for f in sorted(glob.glob(pattern, recursive=True)) if Path(f).is_file()]
    elif p.is_file():
        files = [p]
    else:
        raise InputError(pattern, "source path does not exist", f"fix [source].path in {spec.path}")
    if not files:
        raise InputError(pattern, f"no input files with suffix {', '.join(suffixes)}", f"fix [source].path in {spec.path}")
    # A folder can mix meshes and point clouds of the same shapes (e.g. pottery/meshes + clouds):
    # a point-cloud task prefers the clouds, mesh tasks need meshes.
    # .ply can be either, so it only counts as a point format when nothing else is there.
    wanted = tuple(x for x in POINT_SUFFIXES if x != ".ply") if spec.experiment.task == "pointcloud" else MESH_SUFFIXES
    preferred = [f for f in files if f.suffix.lower() in wanted]
    return preferred or files


def _shape_id(f: Path, root: str) -> str:
    base = Path(root)
    try:
        rel = f.relative_to(base) if base.is_dir() else Path(f.name)
    except ValueError:
        rel = Path(f.name)
    return str(rel.with_suffix("")).replace("/", "_")


def _split_file(spec: Spec) -> dict[str, str]:
    if not spec.source.split_file:
        return {}
    path = Path(spec.source.split_file)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(path, f"split file unreadable: {exc}", 'it must be JSON: {"shape_id": "train" | "val" | "test", ...}') from exc
    bad = {k: v for k, v in data.items() if v not in SPLITS}
    if bad:
        k, v = next(iter(bad.items()))
        raise InputError(path, f"split of {k!r} is {v!r}", "use train, val or test")
    return data


def _load_file(f: Path) -> Loaded:
    if f.suffix.lower() in MESH_SUFFIXES and not _is_point_ply(f):
        v, faces = load_mesh(f)
        return Loaded(v, faces, None, file_sha256(f))
    points, normals = load_points(f)
    return Loaded(points.astype(np.float64), None, normals, file_sha256(f))


def _is_point_ply(f: Path) -> bool:
    if f.suffix.lower() != ".ply":
        return False
    from .io.points import ply_has_faces

    try:
        return not ply_has_faces(f)
    except InputError:
        return False


def hashed_split(shape_id: str, seed: int, fractions: tuple[float, float, float]) -> str:
    """A seeded, order-independent split: the shape's hash position in [0, 1)."""
    h = int.from_bytes(hashlib.sha256(f"{seed}:{shape_id}".encode()).digest()[:8], "big") / 2**64
    if h < fractions[0]:
        return "train"
    return "val" if h < fractions[0] + fractions[1] else "test"


def shape_seed(seed: int, shape_id: str) -> int:
    """A 63-bit per-shape seed: a shape's DDK noise depends only on it, not on batch or shard."""
    return int.from_bytes(hashlib.sha256(f"ddk:{seed}:{shape_id}".encode()).digest()[:8], "big") >> 1
