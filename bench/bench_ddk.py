"""DDK steps per second: our kernel vs a naive baseline (torch.cdist chamfer + autograd for every term).

Each case runs in its own subprocess so that its peak memory (max RSS) is its own.
Cases: B=16 point clouds of 2048 points (paper point-cloud weights), and one 5k-vertex sphere
mesh against 10k target points (paper mesh weights), on 1 and 2 threads.  Steps start at the
template, the slowest part of a run for the KD-tree (queries far from the surface).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

QUICK = os.environ.get("DDM_BENCH_QUICK") == "1"


def _setup(kind: str):
    import numpy as np
    import torch
    import trimesh

    from pipeline.geometry.ddk import DDKConfig, DeformationKernel
    from pipeline.geometry.template import gaussian_points, sphere_mesh
    from pipeline.geometry.topology import topology_from_faces

    if kind == "pointcloud":
        B, V, M = (4 if QUICK else 16), 2048, 2048
        template = torch.tensor(gaussian_points(V, 0.2, 0), dtype=torch.float32)
        targets = []
        for b in range(B):
            mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.3 + 0.02 * b)
            targets.append(trimesh.sample.sample_surface(mesh, M, seed=b)[0])
        points = torch.tensor(np.stack(targets), dtype=torch.float32)
        cfg = DDKConfig(steps=500, interval=50, lambda_c=1.0, lambda_p=0.01, relaxation_steps=200.0)
        return DeformationKernel(cfg, template), points, None, None
    V, M = 5000, 10000
    v, f = sphere_mesh(V)
    template = torch.tensor(v, dtype=torch.float32)
    box = trimesh.creation.box(extents=(1.1, 0.9, 0.7))
    pts, face = trimesh.sample.sample_surface(box, M, seed=0)
    cfg = DDKConfig(steps=2000, interval=50, lambda_c=1.0, lambda_e=0.8, lambda_n=0.01, lambda_l=0.15,
                    lambda_p=0.01, relaxation_steps=800.0, laplacian_reference="template")
    topo = topology_from_faces(f, V)
    points = torch.tensor(pts, dtype=torch.float32)[None]
    normals = torch.tensor(box.face_normals[face], dtype=torch.float32)[None]
    return DeformationKernel(cfg, template, topo), points, normals, topo


def _naive_step(kernel, x, points, normals, topo):
    """One DDK step with torch.cdist nearest neighbours and autograd through every term."""
    import torch

    from pipeline.geometry import energies as E

    c = kernel.config
    x = x.detach().requires_grad_(True)
    d = torch.cdist(x, points) ** 2  # (B, V, M)
    loss = c.lambda_c * (d.min(-1).values.sum(-1) + d.min(-2).values.sum(-1))
    dx = torch.cdist(x, x) ** 2 + torch.diag_embed(torch.full(x.shape[:2], float("inf")))
    nn_d = torch.topk(dx, c.potential_k, dim=-1, largest=False).values
    loss = loss + c.lambda_p * (1.0 / (1.0 + nn_d)).sum((-1, -2))
    if topo is not None:
        idx = d.argmin(-1)
        topo = kernel.topology
        loss = loss + c.lambda_e * E.edge_length(x, topo)
        loss = loss + c.lambda_l * E.laplacian(x, topo, kernel._delta_template.expand_as(x))
        loss = loss + c.lambda_n * E.normal_consistency(x, topo, E.gather_points(normals, idx))
    (grad,) = torch.autograd.grad(loss.sum(), x)
    return (x - c.eta * grad / c.tau).detach()


def _bound_queries(kernel, x, targets, threads: int) -> float:
    """Seconds of the nearest-neighbour work one DDK step cannot avoid, with scipy's cKDTree and
    nothing else: x's nearest target points (trees of the targets prebuilt, as the kernel's), a
    tree over x, the targets' nearest points of x, and x's potential_k + 1 nearest points of x."""
    from scipy.spatial import cKDTree

    xs = x.double().numpy()
    ys = targets.points.double().numpy()
    k = kernel.config.potential_k + 1
    t0 = time.perf_counter()
    for b, tree in enumerate(targets.index.trees):
        tree.query(xs[b], k=1, workers=threads)
        own = cKDTree(xs[b], leafsize=64)
        own.query(ys[b], k=1, workers=threads)
        if kernel.config.lambda_p > 0:
            own.query(xs[b], k=k, workers=threads)
    return time.perf_counter() - t0


def run_case(method: str, kind: str, threads: int) -> dict:
    import resource

    import torch

    torch.set_num_threads(threads)
    kernel, points, normals, topo = _setup(kind)
    kernel.config = type(kernel.config)(**{**kernel.config.__dict__, "workers": threads})
    if method in ("torch", "bound"):  # the torch terms (the GPU path) on the CPU
        kernel = type(kernel)(kernel.config, kernel.template, topo, compiled=False)
    targets = kernel.prepare(points, normals)
    state: dict = {}
    x = kernel.template.unsqueeze(0).expand(points.shape[0], -1, -1).clone()
    n = {"naive": 2 if QUICK else 4, "ours": 5 if QUICK else 20, "torch": 5 if QUICK else 20, "bound": 5 if QUICK else 20}[method]
    gens = [torch.Generator().manual_seed(i) for i in range(points.shape[0])]
    if method == "ours":  # untimed: loads (or, on a fresh clone, compiles) the numba kernels
        kernel.step(x.clone(), targets, 0, [torch.Generator().manual_seed(0) for _ in gens], {})
    t0 = time.perf_counter()
    dt_bound = 0.0
    for j in range(n):
        if method == "bound":  # time only the queries a step needs, on the states the steps visit
            dt_bound += _bound_queries(kernel, x, targets, threads)
            x = kernel.step(x, targets, j, gens)
        elif method in ("ours", "torch"):
            x = kernel.step(x, targets, j, gens, state)
        else:
            x = _naive_step(kernel, x, points, normals, topo)
    dt = dt_bound if method == "bound" else time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # MiB on Linux
    return {"steps_per_s": n / dt, "peak_mib": peak, "batch": int(points.shape[0])}


def _subprocess(method: str, kind: str, threads: int) -> dict:
    out = subprocess.run(
        [sys.executable, "-m", "bench.bench_ddk", "--case", method, kind, str(threads)],
        check=True, capture_output=True, text=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def _vs_row(name: str, baseline: str, base: dict, ours: dict, note: str) -> dict:
    """A table row: seconds per step of `ours` against `base` (two run_case results)."""
    return {"name": name, "baseline": baseline, "baseline_s": 1.0 / base["steps_per_s"],
            "ours_s": 1.0 / ours["steps_per_s"], "ratio": ours["steps_per_s"] / base["steps_per_s"], "note": note}


def run() -> list[dict]:
    rows = []
    for kind, target in (("pointcloud", 10.0), ("mesh", 15.0)):
        ours_by_threads = {}
        for threads in (1, 2):
            base = _subprocess("naive", kind, threads)
            ours = ours_by_threads[threads] = _subprocess("ours", kind, threads)
            label = f"B={ours['batch']} x 2048 pts" if kind == "pointcloud" else "5k-vertex sphere vs 10k pts"
            rows.append(_vs_row(
                f"DDK step, {label}, {threads} thread(s)",
                f"naive DDK step (dense distances, plain autograd), {threads} thread(s)", base, ours,
                f"target >= {target:g}x; steps/s {ours['steps_per_s']:.2f} vs {base['steps_per_s']:.2f}; "
                f"peak RSS {ours['peak_mib']:.0f} MiB vs {base['peak_mib']:.0f} MiB"))
        ours = ours_by_threads[1]
        rows.append(_vs_row(
            f"DDK step, compiled CPU path vs torch terms, {label}, 1 thread",
            "the same step with the torch terms and per-step KD-trees (the GPU path, run on the CPU)",
            _subprocess("torch", kind, 1), ours,
            "the first 20 steps from the template (the slowest for both); the whole mesh run: `python -m bench mesh`"))
        goal = ("target: within 1.5x of the bound (ratio >= 0.67)" if kind == "pointcloud" else
                "for reference: the mesh target is the whole run, <= 30 s per shape (`python -m bench mesh`); "
                "the first of these steps builds every list")
        rows.append(_vs_row(
            f"DDK step vs its KD-tree bound, {label}, 1 thread",
            "the step's nearest-neighbour queries alone (cKDTree, same states)", _subprocess("bound", kind, 1), ours,
            f"{goal}; the first 20 steps from the template; ours is the compiled path, whose Verlet lists skip "
            "most of the bound's queries"))
    return rows


if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "--case":
        print(json.dumps(run_case(sys.argv[2], sys.argv[3], int(sys.argv[4]))))
    else:
        from bench.__main__ import print_rows

        print_rows(run())
