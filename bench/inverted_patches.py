"""Where a mesh DDK output is turned inside out: its inverted faces grouped into connected patches.

    python -m bench.inverted_patches SPEC SHAPE [--top 8] [--render DIR] [--off-target]

`ddm-pipeline quality` counts `inverted_fraction`: faces whose normal points against the normal
of the target sample nearest their centre. This groups those faces of SHAPE's final frame (SPEC's
trajectory store) into patches that share a vertex and prints the largest, with their centre
and the mean distance of their faces to the target. One large patch is a curtain or an
under-resolved cavity; many single faces are noise along creases. --render draws each of the
largest patches' surroundings (0.3 units around its centre), the output beside the target
(`pipeline.render.render_meshes`). --off-target groups the faces `off_target_area_fraction`
counts instead (farther than 4 sample spacings from every target point: membranes).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import zarr
from scipy.spatial import cKDTree

from data_specs import TrajectoryStore, load_spec
from pipeline.geometry.surface import face_areas
from pipeline.quality import face_target_cosines, off_target_faces
from pipeline.quality_report import target_mesh


def inverted_patches(v: np.ndarray, f: np.ndarray, points: np.ndarray, normals: np.ndarray,
                     off_target: bool = False) -> list[dict]:
    """The inverted faces of (v (V, 3), f (F, 3)) against target samples points / normals (M, 3)
    (with `off_target`: `pipeline.quality.off_target_faces`, the membranes), as patches of faces sharing a vertex, largest first: {"faces": indices, "centre":
    (3,), "distance": mean distance of their centres to the nearest sample, "area": their area}."""
    centres = v[f].mean(axis=1)
    distance, _ = cKDTree(points).query(centres)
    inverted = np.flatnonzero(off_target_faces(v, f, points) if off_target
                              else face_target_cosines(v, f, points, normals) < 0)
    if inverted.size == 0:
        return []
    incidence = sp.csr_matrix((np.ones(3 * len(inverted)), (np.repeat(np.arange(len(inverted)), 3), f[inverted].ravel())),
                              shape=(len(inverted), len(v)))
    _, label = sp.csgraph.connected_components((incidence @ incidence.T) > 0, directed=False)
    patches = [inverted[label == k] for k in range(label.max() + 1)]
    patches.sort(key=len, reverse=True)
    area = face_areas(v, f)
    return [{"faces": p, "centre": centres[p].mean(axis=0), "distance": float(distance[p].mean()),
             "area": float(area[p].sum())} for p in patches]


def _around(v: np.ndarray, f: np.ndarray, centre: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    keep = f[np.linalg.norm(v[f].mean(axis=1) - centre, axis=1) < radius]
    used = np.unique(keep)
    index = np.full(len(v), -1)
    index[used] = np.arange(len(used))
    return v[used], index[keep]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("spec")
    parser.add_argument("shape", help="a shape id of the spec's trajectory store")
    parser.add_argument("--top", type=int, default=8, help="how many of the largest patches to print")
    parser.add_argument("--render", type=Path, help="directory for one PNG per printed patch (its surroundings)")
    parser.add_argument("--off-target", action="store_true",
                        help="group the faces off the target (membranes) instead of the inverted ones")
    args = parser.parse_args()
    spec = load_spec(args.spec)
    store = TrajectoryStore(spec.trajectory_store)
    if args.shape not in store.shape_ids:
        raise SystemExit(f"{spec.trajectory_store}: no shape {args.shape!r}; it holds {', '.join(store.shape_ids)}")
    s = list(store.shape_ids).index(args.shape)
    f = store.template_faces
    v = store.frames(s, 0).astype(np.float64)
    patches = inverted_patches(v, f, np.asarray(store.target_points(s), np.float64), np.asarray(store.target_normals(s), np.float64),
                               off_target=args.off_target)
    total = sum(len(p["faces"]) for p in patches)
    area = face_areas(v, f).sum()
    kind = "off-target" if args.off_target else "inverted"
    print(f"{args.shape}: {total} {kind} faces of {len(f)} ({100 * total / len(f):.2f}%, "
          f"{100 * sum(p['area'] for p in patches) / area:.2f}% of the area) in {len(patches)} patches; "
          f"{sum(len(p['faces']) == 1 for p in patches)} single faces")
    print("| faces | % of the area | centre (x, y, z) | mean distance to the target |")
    print("|---:|---:|---|---:|")
    for p in patches[: args.top]:
        print(f"| {len(p['faces'])} | {100 * p['area'] / area:.2f} | ({', '.join(f'{c:.2f}' for c in p['centre'])}) | {p['distance']:.4f} |")
    if args.render:
        from pipeline.render import render_meshes

        args.render.mkdir(parents=True, exist_ok=True)
        # the target's mesh, when the normalized store keeps it (drawn beside the output)
        norm = zarr.open_group(str(spec.normalized_store), mode="r") if spec.normalized_store.exists() else None
        mesh = target_mesh(norm, s)
        for k, p in enumerate(patches[: args.top]):
            items = [_around(v, f, p["centre"], 0.3)] + ([_around(*mesh, p["centre"], 0.3)] if mesh else [])
            out = render_meshes(items, args.render / f"{args.shape}_{kind}_patch{k}.png", ["DDK output", "target"][: len(items)],
                                cols=2, views=[(0.0, 0.0), (0.0, 180.0), (-50.0, 180.0)])
            print(f"patch {k}: {out}")


if __name__ == "__main__":
    main()
