"""`ddm-pipeline quality`: `pipeline.quality.mesh_quality` over every final frame of a store."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import zarr
from rich.console import Console
from rich.table import Table

from data_specs import Spec, TrajectoryStore

from .quality import mesh_quality, path_to_displacement, target_reference
from .stages.interim import StageError

# Multi-PIE 68-landmark convention: 0-16 the jaw line, 36-47 the eyes, 48-67 the mouth.
FACE_REGIONS = {"mouth": range(48, 68), "jaw": range(0, 17), "eyes": range(36, 48)}


FACE_META = "face_meta.json"


def find_face_meta(spec: Spec, source_paths: list[str]) -> Path | None:
    """The face_meta.json (landmark vertex ids of the template's topology) of a face spec: beside
    the given template (the neutral mesh whose vertex ids it indexes) first, then beside the
    targets, and for each beside the file a symbolic link points to (a folder of links to the
    shared faces); None when there is none."""
    folders = []
    files = [Path(spec.template.path)] if spec.template.kind == "given" and spec.template.path else []
    files += [Path(p) for p in source_paths]
    for path in files:
        folders += [path.parent, path.resolve().parent]
    for folder in dict.fromkeys(folders):  # in order, once each
        if (folder / FACE_META).is_file():
            return folder / FACE_META
    return None


def face_regions(template: np.ndarray, meta: Path, radius: float = 0.08) -> dict[str, np.ndarray] | None:
    """{region: template vertex indices within `radius` (normalised units) of its landmarks} for
    the FACE_REGIONS of a face_meta.json; None when it has no 68-landmark vertex-id list."""
    data = json.loads(meta.read_text())
    ids = next((v for k, v in data.items() if "landmark" in k.lower() and isinstance(v, list)), None)
    if not ids or len(ids) < 68:
        return None
    out = {}
    for name, landmarks in FACE_REGIONS.items():
        points = template[[ids[i] for i in landmarks]]
        d = np.linalg.norm(template[:, None] - points[None], axis=-1).min(1)
        out[name] = np.flatnonzero(d < radius)
    return out


def store_quality(spec: Spec, console: Console | None = None) -> list[dict]:
    """mesh_quality of every complete shape's final frame and its path_to_displacement; for faces
    also the error per FACE_REGIONS (landmarks from :func:`find_face_meta`; ``console`` is told
    when there are none)."""
    store = TrajectoryStore(spec.trajectory_store)
    faces = store.template_faces
    if faces.size == 0:
        raise StageError(f"{spec.trajectory_store}: a point-cloud store has no mesh to assess")
    template = store.template_vertices.astype(np.float64)
    norm = zarr.open_group(str(spec.normalized_store), mode="r") if spec.normalized_store.exists() else None
    ids = store.shape_ids
    src_paths = store.source_paths
    regions = None
    if spec.experiment.task == "face":
        meta = find_face_meta(spec, src_paths)
        regions = face_regions(template, meta) if meta else None
        if regions is None and console is not None:
            where = Path(spec.template.path).parent if spec.template.path else Path(src_paths[0]).parent
            console.print(f"quality: no face-region columns: no {FACE_META} with a 68-landmark vertex-id list beside "
                          f"the template or the targets (put one in {where}; see ../shared/data/faces/{FACE_META})",
                          soft_wrap=True)
    rows = []
    for s in store.shapes():
        frames = store.frames(s)
        v = frames[0].astype(np.float64)
        mesh = target_mesh(norm, s)
        true = mesh[0] if spec.experiment.task == "face" and mesh is not None and mesh[0].shape == v.shape else None
        q = quality_against_target(v, faces, template, store.target_points(s), store.target_normals(s), mesh,
                                   seed=s, true_vertices=true, regions=regions)
        rows.append({"shape_id": ids[s], **q, "path_to_displacement": path_to_displacement(frames)})
    return rows


# the views of `quality --render`: from the front and above, and from behind (where limbs meet)
QUALITY_VIEWS = ((10.0, -60.0), (0.0, 180.0))


def render_store_quality(spec: Spec, rows: list[dict], path: Path) -> Path:
    """A PNG of every complete shape's final frame (two views, QUALITY_VIEWS), each next to its
    normalised target mesh where the normalized store keeps one, titled with the report's
    inverted share and chamfer over the floor from `rows` (`store_quality`'s, same order)."""
    from .render import render_meshes

    store = TrajectoryStore(spec.trajectory_store)
    faces = store.template_faces
    norm = zarr.open_group(str(spec.normalized_store), mode="r") if spec.normalized_store.exists() else None
    meshes, titles = [], []
    for s, row in zip(store.shapes(), rows):
        meshes.append((store.frames(s, 0).astype(np.float64), faces))
        inverted, fit = row.get("inverted_fraction"), row.get("chamfer_to_floor")
        titles.append(f"{row['shape_id']}" + (f": {100 * inverted:.2f}% inverted" if inverted is not None else "")
                      + (f", {fit:.2f}x floor" if fit is not None else ""))
        target = target_mesh(norm, s)
        if target is not None:
            meshes.append(target)
            titles.append(f"{row['shape_id']} target")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return render_meshes(meshes, path, titles, cols=4, views=QUALITY_VIEWS)


def target_mesh(norm: zarr.Group | None, s: int) -> tuple[np.ndarray, np.ndarray] | None:
    """The normalised source mesh of store row s from the normalized store `norm`: (vertices (V, 3)
    float64, faces (F, 3) int64), or None when it keeps none."""
    if norm is None or "meshes" not in norm or str(s) not in norm["meshes"]:
        return None
    m = norm["meshes"][str(s)]
    return np.asarray(m["vertices"][:], np.float64), np.asarray(m["faces"][:], np.int64)


def quality_against_target(v: np.ndarray, faces: np.ndarray, template: np.ndarray, target_points: np.ndarray,
                           target_normals: np.ndarray | None, mesh: tuple[np.ndarray, np.ndarray] | None, seed: int,
                           true_vertices: np.ndarray | None = None, regions: dict | None = None,
                           reference: dict | None = None) -> dict:
    """`mesh_quality` of the output v, plus, when the target's mesh (vertices, faces) is known,
    `target_reference` (seeded with `seed`; or `reference`, that dict computed before for the
    same target, seed and vertex count) and `chamfer_to_floor`."""
    q = mesh_quality(v, faces, template, target_points, target_normals, true_vertices=true_vertices, regions=regions)
    if mesh is not None and mesh[1].size:
        if reference is None:
            reference = target_reference(mesh[0], mesh[1], target_points, v.shape[0], seed=seed)
        q.update(reference, chamfer_to_floor=q["chamfer"] / max(reference["chamfer_floor"], 1e-300))
    return q


def samples_quality(spec: Spec, samples_npy: Path) -> list[dict]:
    """mesh_quality of sampled meshes (`ddm-train sample` writes samples.npy, (n, V, 3)) on the
    store's template faces; the fit columns are against the nearest target of the store (chamfer)."""
    from scipy.spatial import cKDTree

    from .io.meshes import InputError

    store = TrajectoryStore(spec.trajectory_store)
    faces = store.template_faces
    template = store.template_vertices.astype(np.float64)
    if faces.size == 0:
        raise StageError(f"{spec.trajectory_store}: a point-cloud store has no mesh to assess")
    try:
        samples = np.load(samples_npy)
    except (OSError, ValueError) as exc:
        raise InputError(samples_npy, f"unreadable: {exc}", "pass the samples.npy written by `ddm-train sample`") from exc
    if samples.ndim != 3 or samples.shape[1:] != template.shape:
        raise InputError(samples_npy, f"shape {samples.shape} does not match the template's {template.shape}",
                         "sample from a checkpoint trained on this spec's store (GDK samples have no mesh)")
    finite = np.isfinite(samples).all(axis=(1, 2))
    if not finite.all():
        raise InputError(samples_npy, f"sample {int(np.flatnonzero(~finite)[0])} (of {len(samples)}) has NaN or inf "
                         f"coordinates ({int((~finite).sum())} such samples)",
                         "sample again from a checkpoint whose training loss stayed finite")
    rows_done = store.shapes()
    targets = [store.target_points(s) for s in rows_done]
    target_ids = [store.shape_ids[s] for s in rows_done]
    trees = [cKDTree(t) for t in targets]
    rows = []
    for i, v in enumerate(np.asarray(samples, np.float64)):
        tree_v = cKDTree(v)
        cds = [(tr.query(v)[0] ** 2).mean() + (tree_v.query(t)[0] ** 2).mean() for tr, t in zip(trees, targets)]
        nearest = int(np.argmin(cds))
        q = mesh_quality(v, faces, template, targets[nearest], store.target_normals(rows_done[nearest]))
        rows.append({"shape_id": f"sample_{i:04d} (nearest {target_ids[nearest]})", **q})
    return rows


def print_quality(rows: list[dict], console: Console, title: str = "mesh quality of the DDK final frames (t = 0)") -> None:
    cols = ["shape_id", "edge_manifold", "watertight", "euler_unchanged", "flipped_fraction",
            "true_flipped_fraction", "flipped_against_truth_fraction", "inverted_fraction",
            "off_target_area_fraction", "self_intersecting_faces", "target_self_intersecting_faces",
            "min_angle_p5", "aspect_p95", "chamfer", "chamfer_floor", "chamfer_to_floor", "normal_consistency", "error_to_displacement",
            "error_across_to_displacement", "error_along_to_displacement", "normal_only_error_to_displacement",
            *(f"{name}_error_to_displacement" for name in FACE_REGIONS), "path_to_displacement"]
    cols = [c for c in cols if any(c in r for r in rows)]
    table = Table(title=title)
    for c in cols:
        table.add_column(c.replace("_", " "), overflow="fold")
    for r in rows:
        table.add_row(*[_fmt(r.get(c)) for c in cols])
    console.print(table)


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)
