"""Meshes and faces: DDK seconds per shape for the paper's mesh and face configurations on 1 and
2 threads, and sampling seconds per mesh for a tiny model on a 5k-vertex sphere template.

* mesh paths, face paths: the whole run of one shape (2,000 steps on spot, 500 from the neutral
  face to jawOpen), the compiled CPU path against the torch terms, the kernel alone.
* mesh: mesh_shared.toml (5k-vertex sphere template, paper weights) on one shared mesh (spot),
  or on one synthetic blob when ../shared/data is absent.  The paper runs 2,000 steps; a
  measured prefix is extrapolated (the first steps, far from the target, are the slowest).
* thin: mesh_shared_thin.toml's first run (retries off: a shape that misses a goal also runs its
  second kernel) on the shared beast.obj, against the paper's kernel (mesh_shared_paper.toml) on
  it in the same run: issue #14 asked the mesh DDK not to get slower than the paper's.
* face: face_ict.toml (the neutral face, 6,706 vertices, toward jawOpen), the whole 500 steps
  through the ddk stage (store writes included); skipped when the shared faces are absent.
* crossing test: the untangling's self-intersection test (`untangle_every`) on a 5k-vertex sphere
  folded by random bumps (10k faces), the compiled `pipeline.geometry.crossings` against
  pymeshlab's per-face selection (the one `quality` counts), which must find the same faces.
* sampling: the reverse loop of `ddm-train sample` (noise, then one network step) for 40 steps
  with a tiny latent model, untrained: the cost does not depend on the weights.

The path rows' ratio is the torch terms' seconds over the compiled path's; the thin row's, the
paper kernel's over the thin spec's (under 1: slower); every other row's is 1-thread seconds /
2-thread seconds (the baseline is the 1-thread run).
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

QUICK = os.environ.get("DDM_BENCH_QUICK") == "1"
ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("DDM_SHARED_DATA", ROOT.parent / "shared" / "data"))
THREADS = (1, 2)


def _ddk_seconds(spec, threads: int) -> float:
    """Seconds of `run_ddk` computing the spec's one shape again (normalize and template done beforehand)."""
    from rich.console import Console

    from pipeline.stages.deform import run_ddk

    t0 = time.perf_counter()
    report = run_ddk(spec, device="cpu", workers=threads, resume=False, console=Console(quiet=True))
    if report.computed != 1:
        raise RuntimeError(f"expected one shape computed, got {report.computed}")
    return time.perf_counter() - t0


def _prepare(spec) -> None:
    from rich.console import Console

    from pipeline.stages.normalize import run_normalize
    from pipeline.stages.template import run_template

    quiet = Console(quiet=True)
    run_normalize(spec, console=quiet)
    run_template(spec, console=quiet, device="cpu")


def _ddk_row(name: str, spec, full_steps: int, measured: int, source: str) -> dict:
    # the full run's tau, so the measured prefix moves as the first steps of the full run do
    spec = spec.replace("ddk", steps=measured, interval=spec.ddk.interval if measured % spec.ddk.interval == 0 else 1,
                        batch_size=1, relaxation_steps=spec.ddk.tau)
    _prepare(spec)
    _ddk_seconds(spec, 1)  # untimed: creates the store, so both timed runs only recompute the shape
    per_shape = {n: _ddk_seconds(spec, n) * full_steps / measured for n in THREADS}
    one, two = per_shape[1], per_shape[2]
    solver = getattr(spec.ddk, "solver", "gradient")
    return {"name": f"{name}, s/shape, 1 vs 2 threads", "baseline": "the same on 1 thread", "baseline_s": one, "ours_s": two, "ratio": one / two,
            "note": (f"{source}; solver {solver}; {measured} of {full_steps} steps measured, x{full_steps / measured:g} extrapolated; "
                     f"{60 / one:.2f} shapes/min on 1 thread, {60 / two:.2f} on 2")}


def _spot_spec(output: Path):
    """mesh_shared.toml on the shared spot.obj alone (a synthetic blob when it is absent), writing
    under output; and a phrase naming the source."""
    from data_specs import SPECS_DIR, load_spec

    spec = load_spec(SPECS_DIR / "mesh_shared.toml").replace("experiment", output=str(output))
    spot = SHARED / "meshes" / "spot.obj"
    if spot.exists():
        return spec.replace("source", path=str(spot), split_fractions=(1.0, 0.0, 0.0)), "shared spot.obj"
    spec = spec.replace("source", path="synthetic:blobs", count=1, split_fractions=(1.0, 0.0, 0.0))
    return spec, f"synthetic blob ({spot} absent)"


def _mesh_row(tmp: Path) -> dict:
    spec, source = _spot_spec(tmp / "mesh")
    return _ddk_row("mesh DDK, 5k-vertex sphere, mesh_shared.toml", spec, 2000, 50 if QUICK else 400, source)


def _mesh_path_row(tmp: Path) -> dict:
    """Issue #15's target: mesh DDK <= 30 s per shape for the paper's 2000 steps on one core."""
    spec, source = _spot_spec(tmp / "mesh_paths")
    return _path_row(spec, source, "mesh DDK, 5k sphere, mesh_shared.toml", 200, 30.0)


def _face_spec(tmp: Path):
    """face_ict.toml toward the shared jawOpen alone, writing under tmp; None without the shared faces."""
    from data_specs import SPECS_DIR, load_spec

    faces = SHARED / "faces"
    if not (faces / "neutral.obj").exists() or not (faces / "jawOpen.obj").exists():
        return None
    spec = load_spec(SPECS_DIR / "face_ict.toml").replace("experiment", output=str(tmp))
    spec = spec.replace("source", path=str(faces / "jawOpen.obj"), split_fractions=(1.0, 0.0, 0.0))
    # the rig found wherever the shared faces are (the spec's patterns are relative to the run directory)
    return spec.replace("template", path=str(faces / "neutral.obj"), basis=(str(faces / "*.obj"),))


def _face_path_row(tmp: Path) -> dict:
    """Issue #14's target: face DDK under 10 s per face for the 500 steps on one core."""
    name = "face DDK, neutral -> jawOpen, face_ict.toml"
    spec = _face_spec(tmp / "face_paths")
    if spec is None:
        return {"name": name, "note": f"skipped: shared faces absent ({SHARED / 'faces'}; set DDM_SHARED_DATA)"}
    return _path_row(spec, "shared jawOpen.obj", name, 100, 10.0)


def _prepared_kernels(spec, steps: int):
    """The spec (its full run's schedule, `steps` of it, one shape per batch) prepared on disk, and
    its first shape's inputs: (spec, compiled kernel, torch kernel, points, normals, levels, the
    levels' seconds). The compiled kernel is warmed up (on a fresh clone the first call compiles)."""
    import torch
    from rich.console import Console

    from pipeline.geometry.ddk import DeformationKernel
    from pipeline.stages.deform import _kernel, _rows, coarse_to_fine_targets, open_or_create_store
    from pipeline.stages.template import read_template

    # the full run's schedule (tau) even when a prefix is measured
    spec = spec.replace("ddk", steps=steps, relaxation_steps=spec.ddk.tau, batch_size=1, retry_with=(), retry_seeds=0,
                        interval=spec.ddk.interval if steps % spec.ddk.interval == 0 else 1)
    _prepare(spec)
    group = open_or_create_store(spec, False, Console(quiet=True))
    compiled = _kernel(group, spec, torch.device("cpu"), 1)
    basis = read_template(spec).basis if spec.template.basis else None  # the same shape basis (fitted on the CPU)
    plain = DeformationKernel(compiled.config, compiled.template, compiled.topology, compiled=False,
                              basis=None if basis is None else torch.tensor(basis))
    points, normals = _rows(group["target_points"], [0]), _rows(group["target_normals"], [0])
    t0 = time.perf_counter()
    levels = (coarse_to_fine_targets(spec, None, [0], [0], points.shape[1], torch.device("cpu"), points, normals)
              if spec.ddk.coarse_to_fine_levels else None)
    level_s = time.perf_counter() - t0  # the target's levels, part of every shape's cost
    # untimed: loads (on a fresh clone, compiles) the numba kernels
    warm, prepared = compiled.template[None].clone(), compiled.prepare(points, normals)  # level-free warm-up
    state = compiled.run_scope(points, normals, [0])
    for j in range(3):
        warm = compiled.step(warm, prepared, j, [torch.Generator().manual_seed(0)], state)
    return spec, compiled, plain, points, normals, levels, level_s


def _path_row(spec, source: str, title: str, quick_steps: int, target_s: float) -> dict:
    """The whole run of one shape (no prefix: the far early steps cost more than the late ones),
    the compiled CPU path (what `ddm-pipeline ddk` runs on a CPU) against the torch terms (the GPU
    path) on the CPU, 1 thread; the kernel alone (no store writes)."""
    steps = quick_steps if QUICK else spec.ddk.steps
    full = spec.ddk.steps
    spec, compiled, plain, points, normals, levels, level_s = _prepared_kernels(spec, steps)
    seconds, chamfer, final = {}, {}, {}
    for name, kernel in (("compiled", compiled), ("torch", plain)):
        t0 = time.perf_counter()
        result = kernel.run(points, normals, [0], levels=levels)
        seconds[name], chamfer[name] = time.perf_counter() - t0 + level_s, float(result.final_chamfer[0])
        final[name] = result.frames[0, 0]
    per_shape = {k: v * full / steps for k, v in seconds.items()}
    apart = float((final["compiled"] - final["torch"]).norm(dim=-1).mean())
    moved = float((final["torch"] - compiled.template).norm(dim=-1).mean())
    return {"name": f"{title}, s/shape, compiled CPU path vs torch terms, 1 thread",
            "baseline": "the torch terms (the GPU path) on the CPU, same run", "baseline_s": per_shape["torch"],
            "ours_s": per_shape["compiled"], "ratio": per_shape["torch"] / per_shape["compiled"],
            "note": (f"{source}; {steps} steps measured{'' if steps == full else f', x{full / steps:g} extrapolated'}; "
                     f"target under {target_s:g} s per shape ({per_shape['compiled']:.1f} s); final chamfer "
                     f"{chamfer['compiled']:.3e} vs {chamfer['torch']:.3e}; final frames {apart:.2e} apart "
                     f"per vertex (mean), the motion {moved:.2e}")}


def _compiled_seconds(spec, quick_steps: int) -> tuple[float, int]:
    """Seconds per shape of the compiled CPU path's whole run of the spec's first shape (1 thread,
    the kernel alone, retries off; under QUICK a prefix of quick_steps, extrapolated), and the
    steps measured."""
    steps = quick_steps if QUICK else spec.ddk.steps
    full = spec.ddk.steps
    spec, compiled, _, points, normals, levels, level_s = _prepared_kernels(spec, steps)
    t0 = time.perf_counter()
    compiled.run(points, normals, [0], levels=levels)
    return (time.perf_counter() - t0 + level_s) * full / steps, steps


def _thin_row(tmp: Path) -> dict:
    """Issue #14: the thin-parts kernel's cost (its first run; a shape that misses a goal runs a
    second kernel too) against the paper's mesh kernel on the same mesh, same process."""
    from data_specs import SPECS_DIR, load_spec

    name = "mesh DDK, mesh_shared_thin.toml (first run), s/shape vs the paper's kernel, 1 thread"
    beast = SHARED / "meshes" / "beast.obj"
    if not beast.exists():
        return {"name": name, "note": f"skipped: shared meshes absent ({beast}; set DDM_SHARED_DATA)"}
    seconds, measured = {}, {}
    for spec_name in ("mesh_shared_paper", "mesh_shared_thin"):
        spec = load_spec(SPECS_DIR / f"{spec_name}.toml").replace("experiment", output=str(tmp / spec_name))
        spec = spec.replace("source", path=str(beast), split_fractions=(1.0, 0.0, 0.0))
        seconds[spec_name], measured[spec_name] = _compiled_seconds(spec, 200)
    paper, thin = seconds["mesh_shared_paper"], seconds["mesh_shared_thin"]
    return {"name": name, "baseline": "mesh_shared_paper.toml (2000 steps), compiled path, same run",
            "baseline_s": paper, "ours_s": thin, "ratio": paper / thin,
            "note": (f"shared beast.obj; {measured['mesh_shared_thin']} of 4000 and {measured['mesh_shared_paper']} of "
                     f"2000 steps measured{' (extrapolated)' if QUICK else ''}; the kernel alone; issue #14's "
                     "reference: 115 s per shape for the paper's kernel on 2026-12-13 (before the compiled path)")}


def _face_row(tmp: Path) -> dict:
    name = "face DDK, neutral -> jawOpen, face_ict.toml"
    spec = _face_spec(tmp / "face")
    if spec is None:
        return {"name": name, "note": f"skipped: shared faces absent ({SHARED / 'faces'}; set DDM_SHARED_DATA)"}
    # the whole 500 steps through the stage (store writes included), no extrapolation
    return _ddk_row(name, spec, 500, 100 if QUICK else 500, "shared jawOpen.obj")


def _sampling_seconds(threads: int, n_meshes: int, steps: int = 40) -> float:
    """Seconds per mesh of the reverse loop of `trainer.sample` on a 5k-vertex sphere template."""
    import torch

    from pipeline.geometry.template import sphere_mesh
    from trainer.model import ModelConfig
    from trainer.network import DDMNetwork
    from trainer.sample import reverse
    from trainer.schedules import PaperStep

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    net = DDMNetwork(ModelConfig.from_size("tiny", "latent")).eval()
    template = torch.tensor(sphere_mesh(5000)[0], dtype=torch.float32)
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        x = template.unsqueeze(0).expand(n_meshes, -1, -1).clone()
        t0 = time.perf_counter()
        z = net.prior.sample(n_meshes, generator=gen)
        rule = PaperStep(template, list(range(steps + 1)), steps, beta=0.05, scale=1.0)
        reverse(net, rule, x, z, gen)
        seconds = time.perf_counter() - t0
    torch.set_num_threads(1)
    return seconds / n_meshes


def _sampling_row() -> dict:
    n = 1 if QUICK else 4
    per = {t: _sampling_seconds(t, n) for t in THREADS}
    return {"name": "sampling, tiny latent model, 5k-vertex sphere template, 40 steps, s/mesh, 1 vs 2 threads",
            "baseline": "the same on 1 thread",
            "baseline_s": per[1], "ours_s": per[2], "ratio": per[1] / per[2],
            "note": f"batch of {n} mesh(es); {1 / per[1]:.2f} meshes/s on 1 thread"}


def _crossings_row(repeats: int = 5 if QUICK else 30) -> dict:
    import numpy as np

    from pipeline.geometry.crossings import crossing_faces
    from pipeline.geometry.template import sphere_mesh
    from pipeline.geometry.untangle import self_intersection_mask

    v, f = sphere_mesh(5000)
    rng = np.random.default_rng(0)
    v = v * (1 + 0.04 * rng.standard_normal((len(v), 1))) + 0.012 * rng.standard_normal(v.shape)
    ours, theirs = crossing_faces(v, f), self_intersection_mask(v, f)  # the first call compiles
    timings = {}
    for name, test in (("ours", crossing_faces), ("pymeshlab", self_intersection_mask)):
        t0 = time.perf_counter()
        for _ in range(repeats):
            test(v, f)
        timings[name] = (time.perf_counter() - t0) / repeats
    same = "the same faces" if np.array_equal(ours, theirs) else f"DIFFERENT faces ({int((ours != theirs).sum())})"
    return {"name": f"crossing test, folded 5k-vertex sphere ({len(f)} faces), s/call",
            "baseline": "pymeshlab per-face selection", "baseline_s": timings["pymeshlab"], "ours_s": timings["ours"],
            "ratio": timings["pymeshlab"] / timings["ours"], "note": f"{int(theirs.sum())} crossing faces, {same}"}


def run() -> list[dict]:
    import torch

    torch.set_num_threads(1)
    rows = []
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        rows.append(_mesh_path_row(tmp))
        rows.append(_mesh_row(tmp))
        rows.append(_thin_row(tmp))
        rows.append(_face_path_row(tmp))
        rows.append(_face_row(tmp))
    rows.append(_crossings_row())
    rows.append(_sampling_row())
    return rows


if __name__ == "__main__":
    from bench.__main__ import print_rows

    print_rows(run())
