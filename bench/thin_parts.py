"""Sphere to mesh on shapes with thin parts that no spec was tuned on: procedural quadrupeds.

    python -m bench.thin_parts [--spec SPEC ...] [--out DIR] [--jobs N] [--render PNG]

Issue #14 measured the mesh kernel on a cow (legs, horns, ears, tail) that is not in the shared
data. This bench builds such shapes itself, so that anyone can rerun it: each quadruped is a union
of capsules and ellipsoids (a signed-distance expression), meshed by pymeshlab's implicit surface
(marching cubes) and decimated to 20,000 faces, then checked to be closed, edge-manifold and of
genus 0 (a sphere can only become a genus-0 shape). Then, for every spec (by default
`mesh_shared.toml`, `mesh_shared_grown.toml` and `mesh_shared_thin.toml`), the spec's three stages run on the quadrupeds in
DIR/<spec name>/ (its `[source] path` and `[experiment] output` replaced, and `[ddk] batch_size` 1 so
that the processes share the two shapes; nothing else changed) and
`ddm-pipeline quality`'s columns are printed per shape: inverted faces and the off-target area in
%, self-intersecting faces, the chamfer over its sampling floor, and whether the mesh stayed
edge-manifold and watertight with its Euler characteristic; then the webs between the legs
(`leg_webs`: the faces in the empty space between the two legs of a pair, and how far down the
gap they reach). Issue #14's goals: under 1% inverted,
no self-intersection beyond the target's own, within 2x of the floor.

The meshes are cached in DIR/meshes (rebuilt when missing); the stores are the pipeline's, so a
second run only reprints (delete DIR/<spec name> to rerun a spec).
"""

from __future__ import annotations

import argparse
import json
import time

from dataclasses import dataclass
from pathlib import Path

import numpy as np

SPECS = Path(__file__).resolve().parents[1] / "data_specs" / "specs"
DEFAULT_SPECS = (SPECS / "mesh_shared.toml", SPECS / "mesh_shared_grown.toml", SPECS / "mesh_shared_thin.toml")
FACES = 20000  # the shared meshes' size after normalisation is 10,000 faces (max_faces)


@dataclass(frozen=True)
class Capsule:
    """The points within `radius` of the segment a-b (same units as the shape, y up)."""
    a: tuple[float, float, float]
    b: tuple[float, float, float]
    radius: float

    def expression(self) -> str:
        a, d = np.array(self.a, float), np.subtract(self.b, self.a)
        offsets = [f"({axis}-({a[k]:.6g}))" for k, axis in enumerate("xyz")]
        along = f"min(max(({'+'.join(f'{o}*{d[k]:.6g}' for k, o in enumerate(offsets))})/{float(d @ d):.6g},0),1)"
        return f"(sqrt({'+'.join(f'({o}-{along}*{d[k]:.6g})^2' for k, o in enumerate(offsets))})-{self.radius:.6g})"


@dataclass(frozen=True)
class Ellipsoid:
    """An axis-aligned ellipsoid; its expression is a distance bound (exact on a ball)."""
    centre: tuple[float, float, float]
    axes: tuple[float, float, float]

    def expression(self) -> str:
        terms = "+".join(f"(({axis}-({c:.6g}))/{r:.6g})^2" for axis, c, r in zip("xyz", self.centre, self.axes))
        return f"((sqrt({terms})-1)*{min(self.axes):.6g})"


def _pairs(make) -> list:
    return [make(side) for side in (-1.0, 1.0)]


def quadruped_parts(kind: str) -> list[Capsule | Ellipsoid]:
    """The parts of quadruped `kind` ('cow' or 'deer'): x forward, y up, z to the side; the body
    spans about 1.4 along x."""
    if kind == "cow":  # stocky: four legs 0.15 apart side to side, horns, ears, a thin tail
        parts: list = [Ellipsoid((0.0, 0.0, 0.0), (0.55, 0.25, 0.25)), Ellipsoid((0.68, 0.12, 0.0), (0.16, 0.12, 0.11)),
                       Capsule((0.55, 0.05, 0.0), (0.68, 0.12, 0.0), 0.09)]
        parts += [Capsule((x, -0.1, z), (x, -0.62, z), 0.055) for x in (-0.38, 0.38) for z in (-0.13, 0.13)]
        parts += _pairs(lambda s: Capsule((0.72, 0.2, 0.05 * s), (0.76, 0.36, 0.18 * s), 0.02))   # horns
        parts += _pairs(lambda s: Capsule((0.6, 0.1, 0.08 * s), (0.58, 0.08, 0.26 * s), 0.025))   # ears
        parts.append(Capsule((-0.5, 0.05, 0.0), (-0.7, -0.35, 0.0), 0.025))                        # tail
        return parts
    if kind == "deer":  # long thin legs, a long neck held up, ears, a short tail
        parts = [Ellipsoid((0.0, 0.0, 0.0), (0.45, 0.18, 0.17)), Ellipsoid((0.62, 0.52, 0.0), (0.15, 0.08, 0.07)),
                 Capsule((0.35, 0.05, 0.0), (0.55, 0.48, 0.0), 0.07)]
        parts += [Capsule((x, -0.08, z), (x, -0.8, z), 0.035) for x in (-0.32, 0.32) for z in (-0.09, 0.09)]
        parts += _pairs(lambda s: Capsule((0.56, 0.58, 0.04 * s), (0.5, 0.68, 0.16 * s), 0.022))  # ears
        parts.append(Capsule((-0.4, 0.05, 0.0), (-0.55, 0.12, 0.0), 0.03))                        # tail
        return parts
    raise ValueError(f"quadruped kind must be 'cow' or 'deer', got {kind!r}")


KINDS = ("cow", "deer")


def leg_gaps(kind: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """Boxes (lo (3,), hi (3,)) of empty space between the two legs of each side-by-side pair of
    quadruped `kind`, in its own coordinates: as long as the leg's diameter along x, the middle of
    the gap (half its width) across z, from a leg's radius above the hooves' lowest point to a leg's
    radius below the body's underside at z = 0. No part of the target lies in them: a mesh face
    there belongs to a web between the legs (`leg_webs`)."""
    parts = quadruped_parts(kind)
    body = parts[0]
    legs = [p for p in parts if isinstance(p, Capsule) and p.a[0] == p.b[0] and p.a[2] == p.b[2] and p.a[1] > p.b[1]]
    boxes = []
    for x in sorted({leg.a[0] for leg in legs}):
        pair = [leg for leg in legs if leg.a[0] == x]
        r = pair[0].radius
        inner = min(abs(leg.a[2]) for leg in pair) - r  # half the gap between the two inner walls
        underside = body.centre[1] - body.axes[1] * np.sqrt(max(0.0, 1 - ((x - body.centre[0]) / body.axes[0]) ** 2))
        bottom = min(leg.b[1] for leg in pair) - r
        boxes.append((np.array([x - r, bottom + r, -inner / 2]), np.array([x + r, underside - r, inner / 2])))
    return boxes


def leg_webs(vertices: np.ndarray, faces: np.ndarray, kind: str, center: np.ndarray, scale: float) -> dict:
    """How far a mesh webs the legs of quadruped `kind`: {"gap_faces": the faces whose centroids lie
    in one of `leg_gaps(kind)`, "web_depth": how far down the deepest of them reaches, as a share of
    its gap's height from the top (0 when no face is in a gap; 1: the web reaches the hooves)}. The
    mesh's vertices (V, 3) are in the normalised frame, x = (raw - center) / scale."""
    centroids = np.asarray(vertices, np.float64)[np.asarray(faces)].mean(1) * scale + np.asarray(center)
    count, depth = 0, 0.0
    for lo, hi in leg_gaps(kind):
        inside = ((centroids > lo) & (centroids < hi)).all(1)
        count += int(inside.sum())
        if inside.any():
            depth = max(depth, float((hi[1] - centroids[inside, 1].min()) / (hi[1] - lo[1])))
    return {"gap_faces": count, "web_depth": round(depth, 2)}


def quadruped_mesh(kind: str, voxel: float = 0.01, faces: int = FACES) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) float64 and faces (F, 3) int64 of quadruped `kind`: the zero level of the
    union (min) of its parts' distances, meshed at `voxel` and decimated to about `faces`.
    Raises ValueError unless the result is closed, edge-manifold, consistently wound and of genus 0
    (a part thinner than about 3 voxels breaks into handles and holes)."""
    import pymeshlab
    import trimesh

    parts = quadruped_parts(kind)
    expression = parts[0].expression()
    for part in parts[1:]:
        expression = f"min({expression},{part.expression()})"
    lo, hi = _bounds(parts)
    ms = pymeshlab.MeshSet()
    ms.create_implicit_surface(expr=expression, voxelsize=voxel, minx=lo[0], miny=lo[1], minz=lo[2],
                               maxx=hi[0], maxy=hi[1], maxz=hi[2])
    ms.meshing_merge_close_vertices()
    ms.meshing_decimation_quadric_edge_collapse(targetfacenum=faces, preservenormal=True, preservetopology=True)
    m = ms.current_mesh()
    mesh = trimesh.Trimesh(m.vertex_matrix(), m.face_matrix(), process=True)
    if mesh.volume < 0:
        mesh.invert()
    if not (mesh.is_watertight and mesh.is_winding_consistent and mesh.euler_number == 2):
        raise ValueError(f"quadruped {kind!r} at voxel {voxel}: not a closed genus-0 surface (watertight "
                         f"{mesh.is_watertight}, Euler {mesh.euler_number}); use a smaller voxel")
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)


def _bounds(parts: list) -> tuple[np.ndarray, np.ndarray]:
    """A box around every part, one tenth wider on each side."""
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for p in parts:
        if isinstance(p, Capsule):
            ends = np.array([p.a, p.b])
            lo, hi = np.minimum(lo, ends.min(0) - p.radius), np.maximum(hi, ends.max(0) + p.radius)
        else:
            lo, hi = np.minimum(lo, np.subtract(p.centre, p.axes)), np.maximum(hi, np.add(p.centre, p.axes))
    pad = 0.1 * (hi - lo).max()
    return lo - pad, hi + pad


def write_quadrupeds(folder: Path, kinds=KINDS) -> list[Path]:
    """DIR/KIND.obj for every kind (built when missing)."""
    import trimesh

    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for kind in kinds:
        path = folder / f"{kind}.obj"
        if not path.is_file():
            v, f = quadruped_mesh(kind)
            trimesh.Trimesh(v, f, process=False).export(path)
        paths.append(path)
    return paths


def run_spec(spec_path: Path, meshes: Path, out: Path, jobs: int) -> tuple[list[dict], float, object]:
    """The spec's three stages on the quadrupeds in `meshes`, output in `out`; the quality rows,
    the seconds the stages took, and the spec as run."""
    from data_specs import load_spec
    from pipeline.stages.deform import run_ddk_jobs
    from pipeline.stages.normalize import run_normalize
    from pipeline.stages.template import run_template
    from pipeline.quality_report import store_quality

    spec = (load_spec(spec_path).replace("source", path=str(meshes / "*.obj"), split_fractions=(1.0, 0.0, 0.0))
            .replace("experiment", output=str(out))
            .replace("ddk", batch_size=1))  # one shape per batch: --jobs shares the few shapes between processes
    out.mkdir(parents=True, exist_ok=True)
    written = out / spec_path.name  # the shards of --jobs reload the spec from its file
    written.write_text(f"# {spec_path} with [source] path, [experiment] output and [ddk] batch_size replaced by bench.thin_parts\n"
                       + spec.to_toml())
    spec = load_spec(written)
    t0 = time.perf_counter()
    run_normalize(spec)
    run_template(spec, device="cpu")
    run_ddk_jobs(spec, jobs, device="cpu")
    return store_quality(spec), time.perf_counter() - t0, spec


COLUMNS = ("inverted_fraction", "off_target_area_fraction", "self_intersecting_faces",
           "target_self_intersecting_faces", "chamfer_to_floor", "edge_manifold", "watertight", "euler_unchanged")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--spec", type=Path, action="append", default=None,
                    help="a mesh spec to run (repeatable); default mesh_shared.toml, mesh_shared_grown.toml and mesh_shared_thin.toml")
    ap.add_argument("--out", type=Path, default=Path("runs/thin_parts"), help="the meshes and one run per spec go here")
    ap.add_argument("--jobs", type=int, default=2, help="DDK processes (2 on a 2-core machine)")
    ap.add_argument("--render", type=Path, default=None,
                    help="write a PNG of the quadrupeds and every spec's final meshes")
    args = ap.parse_args()
    meshes = write_quadrupeds(args.out / "meshes")
    finals = []
    for spec_path in args.spec or DEFAULT_SPECS:
        rows, seconds, spec = run_spec(spec_path, args.out / "meshes", args.out / spec_path.stem, args.jobs)
        print(f"{spec_path.name}: {seconds:.0f} s for the stages")
        webs = _webs(spec)
        for row in rows:
            print(json.dumps({"spec": spec_path.stem, "shape": row["shape_id"],
                              **{k: (round(row[k], 4) if isinstance(row[k], float) else row[k]) for k in COLUMNS},
                              **webs.get(row["shape_id"], {})}))
        finals.append((spec_path.stem, spec))
    if args.render is not None:
        _render(meshes, finals, args.render)
        print(f"wrote {args.render}")


def webs_of(spec, shape: str, vertices: np.ndarray, faces: np.ndarray) -> dict:
    """`leg_webs` of a final mesh of shape `shape` (a quadruped kind) of `spec`'s stores, in the frame
    its normalized store recorded; {} for a shape that is not a quadruped of this bench."""
    import zarr

    from data_specs import TrajectoryStore

    if shape not in KINDS:
        return {}
    norm = zarr.open_group(str(spec.normalized_store), mode="r")
    s = list(TrajectoryStore(spec.trajectory_store).shape_ids).index(shape)
    return leg_webs(vertices, faces, shape, norm["center"][s], float(norm["scale"][s]))


def _webs(spec) -> dict:
    """{shape: `leg_webs` of its stored final mesh} over the quadrupeds of spec's trajectory store."""
    from data_specs import TrajectoryStore

    store = TrajectoryStore(spec.trajectory_store)
    return {shape: webs_of(spec, shape, np.asarray(store.frames(s)[0], np.float64), store.template_faces)
            for s, shape in enumerate(store.shape_ids) if shape in KINDS}


def _render(meshes: list[Path], finals: list, path: Path) -> None:
    import zarr

    from data_specs import TrajectoryStore
    from pipeline.quality_report import target_mesh
    from pipeline.render import render_meshes

    items, titles = [], []
    for mesh_path in meshes:
        for k, (name, spec) in enumerate(finals):
            store = TrajectoryStore(spec.trajectory_store)
            s = list(store.shape_ids).index(mesh_path.stem)
            if k == 0:  # the target as the specs normalised it (the same frame for every mesh spec)
                items.append(target_mesh(zarr.open_group(str(spec.normalized_store), mode="r"), s))
                titles.append(f"{mesh_path.stem}: target")
            items.append((np.asarray(store.frames(s)[0], np.float64), store.template_faces))
            titles.append(f"{mesh_path.stem}: {name}")
    render_meshes(items, path, titles=titles, cols=1 + len(finals), views=[(10, -60), (0, 90), (-30, 0)])


if __name__ == "__main__":
    main()
