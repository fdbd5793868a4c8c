"""Sphere-to-mesh kernel settings, tried on the targets of an existing mesh store.

    python -m bench.mesh_sweep SPEC SHAPE[,SHAPE...] [--set FIELD=VALUE ...] [--save DIR] [--seed N] [--frames DIR]

Runs the DDK of SPEC's [ddk] section (with each --set override, e.g. tangential_smoothing=0.1)
on the named shapes of SPEC's trajectory store (its template and target samples, so run
`ddm-pipeline precompute SPEC` first) and prints one quality row per shape: the columns of
`ddm-pipeline quality` (flipped and inverted faces and the off-target area in %, self-intersecting
faces next to the target's own, chamfer next to its sampling floor), for `bench.thin_parts`' quadrupeds
the webs between their legs (gap_faces, web_depth: `bench.thin_parts.leg_webs`), and the seconds of DDK. Nothing is written to
the store: it is for comparing kernel settings on the same targets. With `[ddk] retry_with` or `retry_seeds`
a shape whose first run misses a goal is run again as the deform stage does (`pipeline.retry`,
`pipeline.stages.deform.Retries`, its log lines printed), and the row says which run was kept
("kept": "first", "retry", ...; ddk_s counts every run). --save writes each final mesh
as DIR/SHAPE.obj (MeshLab, Blender); --frames DIR draws each shape's mesh along the run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
import tomllib

from pathlib import Path

import torch
import trimesh
import zarr
from rich.console import Console

from data_specs import SPECS_DIR, Spec, TrajectoryStore, load_spec
from pipeline.geometry.ddk import DDKConfig, DeformationKernel
from pipeline.geometry.topology import topology_from_faces
from pipeline.quality_report import quality_against_target, target_mesh
from pipeline.retry import run_label
from pipeline.sources import shape_seed
from pipeline.stages.deform import Retries, coarse_to_fine_targets, target_meshes

from .thin_parts import webs_of


def _override(text: str) -> tuple[str, object]:
    name, _, value = text.partition("=")
    if not name or not value:
        raise argparse.ArgumentTypeError(f"--set needs FIELD=VALUE, got {text!r}")
    return name, tomllib.loads(f"v = {value}")["v"]


def drift_from_shipped(spec: Spec, overrides: dict) -> list[str]:
    """The [ddk] fields where `spec` differs from the shipped spec of the same [experiment] name
    (data_specs/specs/NAME.toml), other than `overrides` and batch_size, as "field: value (shipped
    value)"; [] when no shipped spec has that name. A store's spec file lists every field with
    the values of the day it was written, so a sweep on an old store can run values that the
    shipped spec no longer has."""
    shipped_path = SPECS_DIR / f"{spec.experiment.name}.toml"
    if not shipped_path.exists():
        return []
    shipped = load_spec(shipped_path).ddk
    return [f"{f.name}: {getattr(spec.ddk, f.name)!r} (shipped {getattr(shipped, f.name)!r})"
            for f in dataclasses.fields(shipped)
            if f.name not in overrides and f.name != "batch_size" and getattr(spec.ddk, f.name) != getattr(shipped, f.name)]


def sweep_rows(spec: str | Spec, shapes: list[str], overrides: dict, save: Path | None = None,
               base_seed: int | None = None, frames: Path | None = None) -> list[dict]:
    """Quality rows (dicts) of the DDK final frames of `shapes` with `overrides` on the spec's [ddk]
    (a path or a loaded Spec); `base_seed` replaces its [experiment] seed in the shapes' noise and
    level seeds (other noise and samples, the same targets). `frames`: a folder for one picture per
    shape of its mesh along the run (`draw_frames`)."""
    spec = spec if isinstance(spec, Spec) else load_spec(spec)
    drift = drift_from_shipped(spec, overrides)
    if drift:
        print(f"[ddk] this spec differs from the shipped {spec.experiment.name}.toml in: " + "; ".join(drift))
    spec = spec.replace("ddk", **overrides)  # validated again
    ddk = spec.ddk
    store = TrajectoryStore(spec.trajectory_store)
    norm = zarr.open_group(str(spec.normalized_store), mode="r")
    template = torch.tensor(store.template_vertices)
    faces = store.template_faces
    topology = topology_from_faces(faces, len(template))
    kernel = DeformationKernel(DDKConfig.from_section(ddk), template, topology)
    meshes = target_meshes(spec) if ddk.coarse_to_fine_levels or ddk.retries else None
    # [ddk] retry_with / retry_seeds: the stage's further tries for the shapes the first run misses a goal on
    seeded = spec if base_seed is None else spec.replace("experiment", seed=base_seed)  # the retries' noise seeds
    retries = (Retries(zarr.open_group(str(spec.trajectory_store), mode="r"), seeded, torch.device("cpu"), 1, meshes, kernel)
               if ddk.retries else None)
    ids = list(store.shape_ids)
    rows = []
    for name in shapes:
        if name not in ids:
            raise SystemExit(f"{spec.trajectory_store}: no shape {name!r}; it holds {', '.join(ids)}")
        s = ids.index(name)
        points, normals = store.target_points(s), store.target_normals(s)
        t0 = time.perf_counter()
        # the store's own noise seed: the spec's kernel reproduces the stored trajectory
        seed = shape_seed(spec.experiment.seed if base_seed is None else base_seed, name)
        levels = (coarse_to_fine_targets(spec, meshes, [s], [seed], len(points), torch.device("cpu"),
                                         torch.tensor(points)[None], torch.tensor(normals)[None])
                  if ddk.coarse_to_fine_levels else None)
        result = kernel.run(torch.tensor(points)[None], torch.tensor(normals)[None], seeds=[seed], levels=levels)
        mesh = target_mesh(norm, s)
        if mesh is None:
            raise SystemExit(f"{spec.normalized_store}: no normalised mesh of {name!r} (rerun `ddm-pipeline normalize`)")
        kept = ""
        if retries is not None:
            # the stage's own tries (pipeline.stages.deform.Retries), on this one shape
            frames_np, chamfer_np = result.frames.numpy().copy(), result.final_chamfer.numpy().copy()
            run = retries.improve(frames_np, chamfer_np, [s], [s], torch.tensor(points)[None], levels, Console())[0]
            result = dataclasses.replace(result, frames=torch.from_numpy(frames_np), final_chamfer=torch.from_numpy(chamfer_np))
            kept = run_label(run)
        seconds = time.perf_counter() - t0
        v = result.frames[0, 0].double().numpy()
        if frames is not None:
            draw_frames(result.frames[0].double().numpy(), faces, ddk.interval, frames / f"{name}_frames.png")
        if save is not None:
            save.mkdir(parents=True, exist_ok=True)
            trimesh.Trimesh(v, faces, process=False).export(save / f"{name}.obj")
        q = quality_against_target(v, faces, template.double().numpy(), points, normals, mesh, seed=s)
        rows.append({"shape": name, "ddk_s": round(seconds, 1),
                     "flipped_%": round(100 * q["flipped_fraction"], 2),
                     "inverted_%": round(100 * q["inverted_fraction"], 2),
                     "off_target_area_%": round(100 * q["off_target_area_fraction"], 2),
                     "self_intersecting": q["self_intersecting_faces"],
                     "target_self_intersecting": q["target_self_intersecting_faces"],
                     "chamfer_e4": round(1e4 * q["chamfer"], 2), "floor_e4": round(1e4 * q["chamfer_floor"], 2),
                     "chamfer_to_floor": round(q["chamfer_to_floor"], 2),
                     "min_angle_p5": round(q["min_angle_p5"], 1),
                     "valid": bool(q["edge_manifold"] and q["watertight"] and q["euler_unchanged"]),
                     **webs_of(spec, name, v, faces), **({"kept": kept} if kept else {})})
    return rows


FRAME_SHARES = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.8, 1.0)  # of the steps
FRAME_VIEWS = ((0.0, 180.0), (-60.0, 180.0))  # from behind and from below behind: where limbs meet


def draw_frames(frames, faces, interval: int, path: Path) -> None:
    """A PNG of the mesh at FRAME_SHARES of the run; frames (K, V, 3), frame 0 the last step."""
    from pipeline.render import render_meshes

    last = len(frames) - 1
    picks = [round(last * share) for share in FRAME_SHARES]
    path.parent.mkdir(parents=True, exist_ok=True)
    render_meshes([(frames[last - k], faces) for k in picks], path,
                  titles=[f"step {k * interval}" for k in picks], cols=4, views=FRAME_VIEWS)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("spec", help="a mesh spec whose store exists, e.g. data_specs/specs/mesh_shared.toml")
    ap.add_argument("shapes", help="comma-separated shape ids of its store, e.g. spot,beast")
    ap.add_argument("--set", dest="overrides", type=_override, action="append", default=[],
                    help="FIELD=VALUE override of the [ddk] section (TOML value), repeatable")
    ap.add_argument("--save", type=Path, default=None, help="write each final mesh as SAVE/SHAPE.obj")
    ap.add_argument("--frames", type=Path, default=None,
                    help="draw each shape's mesh at 10%%, 20%%, ... 60%%, 80%% and 100%% of the steps, from behind and "
                         "below, as FRAMES/SHAPE_frames.png (when a membrane forms)")
    ap.add_argument("--seed", type=int, default=None,
                    help="the seed the shapes' DDK noise and level samples are drawn from, in place of the spec's "
                         "[experiment] seed (which reproduces the store's trajectories); another tells a setting from luck")
    args = ap.parse_args()
    torch.set_num_threads(1)
    overrides = dict(args.overrides)
    print(f"[ddk] overrides: {overrides or 'none'}")
    for row in sweep_rows(args.spec, args.shapes.split(","), overrides, args.save, args.seed, args.frames):
        print(json.dumps(row))


if __name__ == "__main__":
    main()
