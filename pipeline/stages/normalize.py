"""Stage 1, `normalize`: load, clean, centre/scale and sample every input into normalized.zarr.

Output (pipeline-internal, may change freely; the trainer never reads it):
points/normals (S, M, 3) float32, center (S, 3), scale (S,), shape_id/source_path/source_sha256
(S,) str, split (S,) uint8, and for mesh tasks the cleaned normalized mesh of every shape under
``meshes/<index>/{vertices,faces}``.  Written to ``<store>.partial`` and renamed when complete,
so an interrupted run never leaves a half store.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zarr
from rich.console import Console
from rich.table import Table

from data_specs import SPLITS, Spec

from ..geometry.normalize import normalize_vertices
from ..geometry.surface import sample_surface
from ..io.meshes import InputError, clean_mesh, decimate, load_mesh
from ..progress import progress_bar
from ..sources import Loaded, Source, discover_sources, hashed_split, shape_seed
from .interim import (StageError, content_fingerprint, files_bytes, files_fingerprint, is_up_to_date, open_checked,
                      partial_path, publish, same_bytes)


@dataclass
class NormalizeReport:
    store: Path
    kept: list[str] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)  # (file, reason)
    cleaned: dict[str, dict[str, int]] = field(default_factory=dict)
    up_to_date: bool = False


def normalize_sha256(spec: Spec) -> str:
    d = spec.precompute_dict()
    key = {"task": d["experiment"]["task"], "seed": d["experiment"]["seed"], "source": d["source"], "normalize": d["normalize"],
           "template_path": spec.template.path if spec.template.kind == "given" else ""}
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()


def run_normalize(spec: Spec, strict: bool = False, force: bool = False, console: Console | None = None) -> NormalizeReport:
    console = console or Console()
    store = spec.normalized_store
    report = NormalizeReport(store)
    sha = normalize_sha256(spec)
    sources = discover_sources(spec)
    inputs = inputs_sha256(spec, sources)
    if not force and is_up_to_date(store, sha):
        g = zarr.open_group(str(store), mode="r")
        # a new (path, size, mtime) fingerprint: new times only, or new bytes (_same_bytes tells)
        new_fingerprint = g.attrs.get("upstream_sha256") != inputs
        if not new_fingerprint or _same_bytes(g, spec, sources):
            if new_fingerprint:
                _record_inputs(store, inputs)
            report.up_to_date = True
            report.kept = list(g["shape_id"][:])
            why = ": the input files' times changed, not their bytes" if new_fingerprint else ""
            console.print(f"normalize: {store} is up to date ({len(report.kept)} shapes){why}; --force rebuilds it")
            return report
        console.print(f"normalize: the input files changed since {store} was written (edited, added or removed); "
                      f"rebuilding it")
    reference = _shared_frame(spec, sources) if spec.normalize.shared else None
    rows = []
    with progress_bar(console) as bar:
        task = bar.add_task("normalize", total=len(sources))
        for src in sources:
            try:
                rows.append(_normalize_one(spec, src, reference, report))
                report.kept.append(src.shape_id)
            except Exception as exc:  # one bad file must not stop the others; it is reported below
                reason = exc.reason if isinstance(exc, InputError) else f"{type(exc).__name__}: {exc}"
                report.skipped.append((src.path, reason))
                if strict:
                    raise StageError(f"normalize --strict: {src.path}: {reason}") from exc
            bar.advance(task)
    _print_summary(console, report, len(sources))
    if not rows:
        raise StageError(f"normalize: no usable shape among {len(sources)} inputs of {spec.source.path}; see the table above")
    _write(store, spec, sha, rows, inputs)
    return report


def _shared_frame(spec: Spec, sources: list[Source]) -> tuple[np.ndarray, float]:
    """One centre and scale for every shape (faces: from the neutral template, else the first shape)."""
    if spec.template.kind == "given":
        v, _ = load_mesh(spec.template.path)
    else:
        v = sources[0].load().vertices
    _, center, scale = normalize_vertices(v, spec.normalize.convention)
    return center, scale


def _normalize_one(spec: Spec, src: Source, reference, report: NormalizeReport) -> dict:
    loaded: Loaded = src.load()
    n = spec.normalize.n_points
    seed = shape_seed(spec.experiment.seed, src.shape_id) % (2**32)
    v, faces = loaded.vertices, loaded.faces
    if faces is not None:
        v, faces, cleaned = clean_mesh(v, faces)
        removed = {k: n for k, n in cleaned.items() if not k.endswith(("_in", "_out")) and n}
        if removed:
            report.cleaned[src.path] = removed
        if len(faces) == 0:
            raise InputError(src.path, "no faces left after cleaning (degenerate mesh)")
        if spec.experiment.task == "mesh" and len(faces) > spec.normalize.max_faces:
            v, faces = decimate(v, faces, spec.normalize.max_faces)
    elif spec.experiment.task != "pointcloud":
        raise InputError(src.path, f"a point cloud cannot be a target of a {spec.experiment.task} task", "give meshes")
    if reference is None:
        v, center, scale = normalize_vertices(v, spec.normalize.convention)
    else:
        center, scale = reference
        v = (v - center) / scale
    if faces is not None:
        points, normals = sample_surface(v, faces, n, seed=seed, method=spec.normalize.sampling)
        has_normals = True
    else:
        points, normals, has_normals = _resample_cloud(src.path, v, loaded.normals, n, seed)
    split = src.split or hashed_split(src.shape_id, spec.experiment.seed, spec.source.split_fractions)
    return {
        "shape_id": src.shape_id, "source_path": src.path, "sha256": loaded.sha256, "split": SPLITS[split],
        "points": points.astype(np.float32), "normals": normals.astype(np.float32), "has_normals": has_normals,
        "center": np.asarray(center, np.float64), "scale": float(scale),
        "vertices": None if faces is None else v.astype(np.float32), "faces": faces,
    }


def _resample_cloud(path: str, v: np.ndarray, normals, n: int, seed: int):
    if len(v) < n:
        raise InputError(path, f"has {len(v)} points, the spec asks for normalize.n_points = {n}", "lower n_points or give denser clouds")
    keep = np.sort(np.random.default_rng(seed).choice(len(v), n, replace=False)) if len(v) > n else np.arange(n)
    if normals is None:
        return v[keep], np.zeros((n, 3)), False
    return v[keep], normals[keep], True


def _print_summary(console: Console, report: NormalizeReport, total: int) -> None:
    table = Table(title=f"normalize: {len(report.kept)} of {total} inputs kept")
    table.add_column("file", overflow="fold")
    table.add_column("status")
    table.add_column("reason / cleaning", overflow="fold")
    for path, reason in report.skipped:
        table.add_row(path, "[red]skipped", reason)
    for path, cleaned in report.cleaned.items():
        table.add_row(path, "[yellow]cleaned", ", ".join(f"{k}={v}" for k, v in cleaned.items() if v))
    if report.skipped or report.cleaned:
        console.print(table)
    else:
        console.print(f"normalize: all {total} inputs kept, none needed cleaning")


def inputs_sha256(spec: Spec, sources) -> str:
    """Fingerprint of the files normalize reads: every source (path, size, mtime) and a given template."""
    paths = [s.path for s in sources]
    if spec.template.kind == "given":
        paths.append(spec.template.path)
    return files_fingerprint(paths)


def _same_bytes(g: zarr.Group, spec: Spec, sources) -> bool:
    """Whether the sources differ from those the store `g` was built from in their sizes or times
    only, not their bytes: the same paths, in order, each with the sha256 recorded for it, and a
    given template with the bytes recorded for it. A copied or re-mounted dataset keeps its bytes
    but not its modification times, and must not cost a rebuild. False when that cannot be told: a
    source that was skipped (it has no row), a given template of a store from before its bytes were
    recorded, or a store from before the fingerprint (rebuilt)."""
    if not g.attrs.get("upstream_sha256") or "source_path" not in g or "source_sha256" not in g:
        return False
    if spec.template.kind == "given" and not same_bytes(g.attrs.get("template_bytes"), [spec.template.path]):
        return False
    paths = [str(p) for p in g["source_path"][:]]
    return paths == [s.path for s in sources] and same_bytes(dict(zip(paths, map(str, g["source_sha256"][:]))), paths)


def _record_inputs(store: Path, inputs: str) -> None:
    """Record the inputs' new fingerprint in the store (same bytes, new times), so the next check is
    cheap again; a read-only store is left as it is (the bytes are checked each time then)."""
    try:
        zarr.open_group(str(store), mode="r+").attrs["upstream_sha256"] = inputs
    except (OSError, PermissionError, ValueError):
        pass


def _write(store: Path, spec: Spec, sha: str, rows: list[dict], inputs: str = "") -> None:
    partial = partial_path(store)
    g = zarr.open_group(str(partial), mode="w")
    S = len(rows)
    for name in ("points", "normals"):
        g.create_array(name, data=np.stack([r[name] for r in rows]), chunks=(1,) + rows[0][name].shape)
    g.create_array("has_normals", data=np.array([r["has_normals"] for r in rows]))
    g.create_array("center", data=np.stack([r["center"] for r in rows]))
    g.create_array("scale", data=np.array([r["scale"] for r in rows]))
    g.create_array("split", data=np.array([r["split"] for r in rows], np.uint8))
    for name, key in (("shape_id", "shape_id"), ("source_path", "source_path"), ("source_sha256", "sha256")):
        arr = g.create_array(name, shape=(S,), dtype=str, chunks=(S,))
        arr[:] = np.array([r[key] for r in rows], dtype=str)
    if rows[0]["faces"] is not None:
        meshes = g.create_group("meshes")
        for i, r in enumerate(rows):
            sub = meshes.create_group(str(i))
            sub.create_array("vertices", data=r["vertices"])
            sub.create_array("faces", data=np.asarray(r["faces"], np.int32))
    content = content_fingerprint(sha, *[r["shape_id"] for r in rows], *[r["sha256"] for r in rows],
                                  np.stack([r["points"] for r in rows]))
    g.attrs.update({"stage": "normalize", "spec_sha256": sha, "task": spec.experiment.task,
                    "convention": spec.normalize.convention, "shared": spec.normalize.shared, "complete": True,
                    "upstream_sha256": inputs, "content_sha256": content,
                    # a given template's bytes, so that new times on them alone cost no rebuild (_same_bytes)
                    "template_bytes": files_bytes([spec.template.path]) if spec.template.kind == "given" else {}})
    publish(partial, store)


def read_normalized(spec: Spec) -> zarr.Group:
    """The normalized store of `spec`, checked against the spec and, for file sources, against the
    files themselves: a stage run alone (`template`, `ddk`) after a source was edited, added or
    removed must not build on the shapes of the old files."""
    g = open_checked(spec.normalized_store, normalize_sha256(spec), f"ddm-pipeline normalize {spec.path}")
    recorded = g.attrs.get("upstream_sha256")
    # synthetic sources are made from the spec, which the spec hash already covers
    if recorded and not spec.source.is_synthetic:
        sources = discover_sources(spec)
        inputs = inputs_sha256(spec, sources)
        if recorded == inputs:
            return g
        if _same_bytes(g, spec, sources):
            _record_inputs(spec.normalized_store, inputs)
            return g
        raise StageError(f"{spec.normalized_store}: the source files under {spec.source.path} changed since it was "
                         f"written (edited, added or removed); rebuild it first with `ddm-pipeline normalize "
                         f"{spec.path}` (or run `ddm-pipeline precompute {spec.path}`)")
    return g
