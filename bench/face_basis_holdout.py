"""The face kernel with a shape basis, each basis member's target deformed with that member held out.

    python -m bench.face_basis_holdout SPEC [--only NAME,NAME...] [--jobs N] [--json FILE]

SPEC is a face spec with a [template] basis (face_ict.toml). Run `ddm-pipeline normalize SPEC`
and `ddm-pipeline template SPEC` first: this reads their stores (the targets' samples, the
neutral and the basis in one frame) and writes nothing to them.

For every target whose source file is itself a basis member, the kernel runs twice: with the
basis less that member (leave-one-out: the target's own shape is not in the rig), and without a
basis (`basis_iterations` = 0, the kernel as it was before the basis). Targets that are not basis
members run with the whole basis and without. Each row is `error_to_displacement` (mean
per-vertex error against the true mesh over the mean true displacement, as `ddm-pipeline
quality` computes it; 1 = no better than not moving) for both, the seconds of each, and the mean
true displacement in the normalized frame, with means at the end. This is the honest figure for
a rig's own shapes: a target in the basis is fitted exactly, which proves nothing.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import torch

from data_specs import load_spec
from pipeline.geometry.ddk import DDKConfig, DeformationKernel
from pipeline.geometry.topology import topology_from_faces
from pipeline.io.meshes import load_mesh
from pipeline.stages.normalize import read_normalized
from pipeline.stages.template import read_template


def _row(spec_path: str, index: int) -> dict:
    torch.set_num_threads(1)
    spec = load_spec(spec_path)
    norm, tmpl = read_normalized(spec), read_template(spec)
    name = Path(str(norm["source_path"][index])).name
    truth, _ = load_mesh(str(norm["source_path"][index]))
    center, scale = np.asarray(norm["center"][index], np.float64), float(norm["scale"][index])
    truth = (truth - center) / scale
    template = tmpl.vertices.astype(np.float64)
    held_out = [k for k, n in enumerate(tmpl.basis_names) if n == name]
    basis = np.delete(tmpl.basis, held_out, axis=0)
    topo = topology_from_faces(tmpl.faces, len(template))
    points = torch.tensor(np.asarray(norm["points"][index]))[None]
    normals = torch.tensor(np.asarray(norm["normals"][index]))[None]
    moved = np.linalg.norm(truth - template, axis=1).mean()
    row = {"shape": str(norm["shape_id"][index]), "held_out": bool(held_out), "displacement": float(moved),
           "basis_size": int(len(basis))}
    for label, iterations in (("basis", spec.ddk.basis_iterations), ("plain", 0)):
        cfg = DDKConfig.from_section(dataclasses.replace(spec.ddk, basis_iterations=iterations))
        kernel = DeformationKernel(cfg, torch.tensor(template, dtype=torch.float32), topo,
                                   basis=torch.tensor(basis) if iterations else None)
        start = time.perf_counter()
        out = kernel.run(points, normals, seeds=[0])
        row[f"{label}_seconds"] = time.perf_counter() - start
        final = out.frames[0, 0].double().numpy()
        row[f"{label}_error_to_displacement"] = float(np.linalg.norm(final - truth, axis=1).mean() / max(moved, 1e-12))
    return row


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("spec", help="a face spec with a [template] basis, normalized and templated")
    parser.add_argument("--only", default="", help="comma-separated shape ids (default: every target)")
    parser.add_argument("--jobs", type=int, default=1, help="processes (one shape each)")
    parser.add_argument("--json", default="", help="also write the rows to this file")
    args = parser.parse_args(argv)
    spec = load_spec(args.spec)
    if not spec.template.basis:
        parser.error(f"{args.spec}: [template] basis is empty: nothing to hold out")
    ids = [str(s) for s in read_normalized(spec)["shape_id"][:]]
    wanted = set(filter(None, args.only.split(",")))
    indices = [i for i, s in enumerate(ids) if not wanted or s in wanted]
    with ProcessPoolExecutor(max(1, args.jobs)) as pool:
        rows = list(pool.map(_row, [args.spec] * len(indices), indices))
    print(f"{'shape':<20} {'held out':>8} {'motion':>8} {'basis':>7} {'plain':>7} {'s basis':>8} {'s plain':>8}")
    for r in rows:
        print(f"{r['shape']:<20} {'yes' if r['held_out'] else 'no':>8} {r['displacement']:8.4f} "
              f"{r['basis_error_to_displacement']:7.3f} {r['plain_error_to_displacement']:7.3f} "
              f"{r['basis_seconds']:8.1f} {r['plain_seconds']:8.1f}")
    for label, group in (("held out", [r for r in rows if r["held_out"]]), ("not in the basis", [r for r in rows if not r["held_out"]])):
        if group:
            b = np.array([r["basis_error_to_displacement"] for r in group])
            p = np.array([r["plain_error_to_displacement"] for r in group])
            print(f"{label}: {len(group)} shapes, mean error / displacement {b.mean():.3f} with the basis, "
                  f"{p.mean():.3f} without (median {np.median(b):.3f} / {np.median(p):.3f}); "
                  f"under 0.3: {(b < 0.3).sum()} / {(p < 0.3).sum()}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
