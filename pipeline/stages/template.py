"""Stage 2, `template`: build X(T) and write template.zarr, template.ply/.obj and template.png."""

from __future__ import annotations

import glob
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import zarr
from rich.console import Console

from data_specs import SPLITS, Spec

from ..geometry.ddk import DDKConfig
from ..geometry.template import average_shape, gaussian_points, sphere_mesh
from ..geometry.surface import vertex_normals
from ..io.meshes import load_mesh, write_obj, write_ply_points
from ..progress import progress_bar
from .interim import (StageError, content_fingerprint, content_sha256, files_bytes, files_fingerprint, is_up_to_date,
                      open_checked, partial_path, publish, same_bytes)
from .normalize import normalize_sha256, read_normalized


@dataclass(frozen=True)
class Template:
    vertices: np.ndarray  # (V, 3) float32, normalized frame
    faces: np.ndarray  # (F, 3) int32, F = 0 for point-cloud templates
    kind: str
    # [template] basis: (K, V, 3) float32 in the template's frame and vertex order, K = 0 without
    basis: np.ndarray | None = None
    basis_names: tuple[str, ...] = ()


def basis_files(spec: Spec) -> list[Path]:
    """The files of `[template] basis` (globs, sorted, duplicates once), less `basis_exclude`
    (file-name patterns) and the template's own file."""
    t = spec.template
    files: dict[Path, None] = {}
    for pattern in t.basis:
        matched = [Path(f) for f in sorted(glob.glob(pattern)) if Path(f).is_file()]
        if not matched:
            raise StageError(f"template: [template] basis pattern {pattern!r} matches no file (relative patterns "
                             f"are read from the run directory, {Path.cwd()}); fix the pattern or remove it")
        for path in matched:
            files[path] = None
    own = Path(t.path).resolve() if t.path else None
    kept = [p for p in files if p.resolve() != own and not any(p.match(x) for x in t.basis_exclude)]
    if t.basis and not kept:
        raise StageError(f"template: [template] basis {list(t.basis)} less basis_exclude {list(t.basis_exclude)} "
                         "leaves no file; loosen basis_exclude")
    return kept


def load_basis(spec: Spec, template_vertices: np.ndarray, template_faces: np.ndarray, center: np.ndarray,
               scale: float, console: Console) -> tuple[np.ndarray, tuple[str, ...]]:
    """The basis meshes in the template's frame (same center and scale), checked to share the
    template's vertex count and faces: (K, V, 3) float32 and their file names."""
    files = basis_files(spec)
    shapes = []
    with progress_bar(console, unit="meshes") as bar:
        task = bar.add_task(f"shape basis: {len(files)} meshes", total=len(files))
        for path in files:
            v, f = load_mesh(path)
            if v.shape != template_vertices.shape or not np.array_equal(f, template_faces):
                raise StageError(f"{path}: a [template] basis mesh must have the template's {len(template_vertices)} "
                                 f"vertices and faces in the same order ({spec.template.path}); it has {len(v)} vertices "
                                 f"and {len(f)} faces{'' if len(f) != len(template_faces) else ' in another order'}. "
                                 "Remove it from the basis (basis_exclude) or re-export it with the template's topology")
            shapes.append((v - center) / scale)
            bar.update(task, advance=1)
    return np.asarray(shapes, np.float32).reshape(len(files), *template_vertices.shape), tuple(p.name for p in files)


def given_files(spec: Spec) -> list:
    """The files a given template is built from: its mesh and every basis mesh ([] for the other
    kinds, built from the spec and the normalized store alone)."""
    if spec.template.kind != "given":
        return []
    return [spec.template.path, *(basis_files(spec) if spec.template.basis else [])]


def given_files_fingerprint(paths: list) -> str:
    """For a given template: the fingerprint (:func:`.interim.files_fingerprint`: path, size,
    mtime) of its files (`given_files`), so that an edited mesh rebuilds template.zarr; "" for the
    other kinds (no files)."""
    return files_fingerprint(paths) if paths else ""


def _new_times_only(store: Path, paths: list, sha: str, norm_part: str, files: str) -> bool:
    """Whether template.zarr is out of date only because the given files `paths` got new times, not
    new bytes (a copied or re-mounted dataset): built for this spec and normalized store, with the
    files' recorded sha256 (`files_bytes`) matching them. Then their new fingerprint `files` is
    recorded (a read-only store is left as it is and checked by bytes each time)."""
    if not files or not store.exists():
        return False
    g = zarr.open_group(str(store), mode="r")
    attrs = g.attrs
    if (attrs.get("spec_sha256") != sha or not attrs.get("complete")
            or attrs.get("upstream_sha256") != f"{norm_part}|files:{attrs.get('files_sha256', '')}"
            or not same_bytes(attrs.get("files_bytes"), paths)):
        return False
    try:
        zarr.open_group(str(store), mode="r+").attrs.update(
            {"files_sha256": files, "upstream_sha256": f"{norm_part}|files:{files}"})
    except (OSError, PermissionError, ValueError):
        pass
    return True


def template_sha256(spec: Spec) -> str:
    d = spec.precompute_dict()
    key = {"template": d["template"], "normalize": normalize_sha256(spec),
           "potential_k": spec.ddk.potential_k}
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()


def build_template(spec: Spec, norm: zarr.Group | None, console: Console, device: str = "cpu",
                   workers: int = 1) -> Template:
    """The template of `spec`; `norm` is its normalized store (read by the caller, checked once),
    needed for the average and a given template."""
    t = spec.template
    if t.kind == "sphere":
        v, f = sphere_mesh(t.n_vertices)
        return Template(v.astype(np.float32), f.astype(np.int32), "sphere")
    if t.kind == "gaussian":
        return Template(gaussian_points(t.n_vertices, t.gaussian_std, spec.experiment.seed).astype(np.float32),
                        np.zeros((0, 3), np.int32), "gaussian")
    if t.kind == "given":
        v, f = load_mesh(t.path)
        if spec.normalize.shared:
            center, scale = np.asarray(norm["center"][0]), float(norm["scale"][0])
        else:
            from ..geometry.normalize import normalize_vertices

            _, center, scale = normalize_vertices(v, spec.normalize.convention)
        basis, names = (load_basis(spec, v, f, center, scale, console) if t.basis else (None, ()))
        return Template(((v - center) / scale).astype(np.float32), f.astype(np.int32), "given", basis, names)
    # average: the data-driven shape over the training split
    split = np.asarray(norm["split"][:])
    train = np.flatnonzero(split == SPLITS["train"])
    if train.size == 0:
        raise StageError(f"template average: {spec.normalized_store} has no training shapes")
    shapes = torch.tensor(np.asarray(norm["points"][np.sort(train)]), dtype=torch.float32, device=device)
    init = torch.tensor(gaussian_points(t.n_vertices, t.gaussian_std, spec.experiment.seed), dtype=torch.float32, device=device)
    cfg = DDKConfig(steps=t.average_steps, interval=t.average_steps, eta=t.average_eta, lambda_c=1.0,
                    lambda_p=t.average_lambda_p, potential_k=spec.ddk.potential_k,  # tau: steps / 2.5
                    noise_std_start=0.0, workers=workers)
    with progress_bar(console, unit="steps") as bar:
        task = bar.add_task(f"average shape over {train.size} training shapes", total=t.average_steps)
        x = average_shape(shapes, init, cfg, t.average_steps, t.average_batch, spec.experiment.seed,
                          progress=lambda j: bar.update(task, completed=j))
    return Template(x.cpu().numpy().astype(np.float32), np.zeros((0, 3), np.int32), "average")


def run_template(spec: Spec, force: bool = False, console: Console | None = None, device: str = "cpu", workers: int = 1) -> Path:
    console = console or Console()
    store = spec.template_store
    sha = template_sha256(spec)
    # the average and a given template are built from the normalized shapes: rebuilt when they change
    norm = read_normalized(spec) if spec.template.kind in ("average", "given") else None
    paths = given_files(spec)
    files = given_files_fingerprint(paths)
    norm_part = content_sha256(norm) if norm is not None else ""
    upstream = norm_part + (f"|files:{files}" if files else "")
    if not force and is_up_to_date(store, sha, upstream):
        console.print(f"template: {store} is up to date; --force rebuilds it")
        return store
    if not force and _new_times_only(store, paths, sha, norm_part, files):
        console.print(f"template: {store} is up to date: the given files' times changed, not their bytes; "
                      "--force rebuilds it")
        return store
    tmpl = build_template(spec, norm, console, device, workers)
    if not np.isfinite(tmpl.vertices).all():
        raise StageError("template: non-finite vertices (the average-shape deformation diverged; lower template.average_eta)")
    partial = partial_path(store)
    g = zarr.open_group(str(partial), mode="w")
    g.create_array("vertices", data=tmpl.vertices)
    faces = tmpl.faces.reshape(-1, 3).astype(np.int32)
    g.create_array("faces", shape=faces.shape, dtype="int32", chunks=(max(1, len(faces)), 3))
    if faces.size:
        g["faces"][:] = faces
    basis = tmpl.basis if tmpl.basis is not None else np.zeros((0, *tmpl.vertices.shape), np.float32)
    g.create_array("basis", shape=basis.shape, dtype="float32", chunks=(1, *tmpl.vertices.shape))
    if basis.size:
        g["basis"][:] = basis
    fingerprint = (content_fingerprint(tmpl.vertices, faces) if not basis.size
                   else content_fingerprint(tmpl.vertices, faces, basis))
    g.attrs.update({"stage": "template", "kind": tmpl.kind, "spec_sha256": sha, "complete": True,
                    "upstream_sha256": upstream, "content_sha256": fingerprint, "files_sha256": files,
                    "files_bytes": files_bytes(paths),
                    "basis_names": list(tmpl.basis_names)})
    publish(partial, store)
    _export(spec, tmpl, console)
    return store


def _export(spec: Spec, tmpl: Template, console: Console) -> None:
    from ..render import render_meshes, render_points

    out = spec.output_dir
    png = out / "template.png"
    if tmpl.faces.size:
        path = write_obj(out / "template.obj", tmpl.vertices, tmpl.faces, vertex_normals(tmpl.vertices, tmpl.faces))
        render_meshes([(tmpl.vertices, tmpl.faces)], png, titles=[f"template ({tmpl.kind}, {len(tmpl.vertices)} vertices)"])
    else:
        path = write_ply_points(out / "template.ply", tmpl.vertices)
        render_points([tmpl.vertices], png, titles=[f"template ({tmpl.kind}, {len(tmpl.vertices)} points)"])
    basis = f", a shape basis of {len(tmpl.basis_names)} meshes" if tmpl.basis_names else ""
    console.print(f"template: {tmpl.kind}, {len(tmpl.vertices)} vertices{basis} -> {spec.template_store}, {path}, {png}")


def read_template(spec: Spec) -> Template:
    """template.zarr of `spec`, refused when it was built for another spec or (stores that record
    it) from a given template or basis files that have changed since."""
    rerun = f"ddm-pipeline template {spec.path}"
    sha = template_sha256(spec)
    g = open_checked(spec.template_store, sha, rerun)
    recorded = g.attrs.get("files_sha256")
    paths = given_files(spec)
    files = given_files_fingerprint(paths)
    norm_part = str(g.attrs.get("upstream_sha256", "")).split("|files:")[0]
    if recorded and recorded != files and not _new_times_only(spec.template_store, paths, sha, norm_part, files):
        raise StageError(f"{spec.template_store}: {spec.template.path} or a [template] basis file changed since it "
                         f"was built; rerun `{rerun}` (and the ddk stage after it)")
    basis = np.asarray(g["basis"][:]) if "basis" in g else None  # stores written before the basis have none
    return Template(np.asarray(g["vertices"][:]), np.asarray(g["faces"][:]), g.attrs["kind"],
                    basis if basis is not None and len(basis) else None, tuple(g.attrs.get("basis_names", ())))
