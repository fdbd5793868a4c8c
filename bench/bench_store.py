"""Store compression: bytes per shape of the quantized trajectory store against lossless float32
(both written in this run from the same DDK frames), the largest coordinate error against its
bound, the reader's speed on both, and what the quantization does to the trainer's figures."""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np

QUICK = os.environ.get("DDM_BENCH_QUICK") == "1"
POTTERY = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "pointclouds" / "pottery"
BITS = 13  # the spec's default [ddk] store_quantum_bits


def _spec(tmp: Path, bits: int) -> Path:
    real = POTTERY.is_dir()
    source = f'path = "{POTTERY / "train"}"\ncount = {8 if QUICK else 24}' if real else f'path = "synthetic:blobs"\ncount = {4 if QUICK else 12}'
    body = f"""
[experiment]
task = "pointcloud"
output = "{tmp / f'b{bits}'}"
[source]
{source}
[normalize]
n_points = 1024
[template]
n_vertices = 1024
average_steps = 40
[ddk]
steps = {40 if QUICK else 200}
interval = {4 if QUICK else 20}
batch_size = 8
store_quantum_bits = {bits}
"""
    path = tmp / f"b{bits}.toml"
    path.write_text(body)
    return path


def _bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def _copy_quantized(src: Path, dst: Path, bits: int) -> None:
    """The same shapes and frames as `src`, written into a store at `bits` (the writer's own path)."""
    import zarr

    from data_specs import create_store, write_shape

    g = zarr.open_group(str(src), mode="r")
    a = dict(g.attrs)
    q = create_store(dst, task=a["task"], template_vertices=np.asarray(g["template_vertices"][:]),
                     template_faces=np.asarray(g["template_faces"][:]), target_points=np.asarray(g["target_points"][:]),
                     target_normals=np.asarray(g["target_normals"][:]), shape_id=list(g["shape_id"][:]),
                     source_path=list(g["source_path"][:]), source_sha256=list(g["source_sha256"][:]),
                     split=np.asarray(g["split"][:]), steps=a["steps"], interval=a["interval"],
                     normalization=a["normalization"], spec=a["spec"], spec_sha256=a["spec_sha256"],
                     pipeline_version=a["pipeline_version"], quantum_bits=bits)
    for s in range(a["n_shapes"]):
        write_shape(q, s, np.asarray(g["frames"][s]), float(g["final_chamfer"][s]))


def _read_seconds(store: Path) -> float:
    import zarr

    g = zarr.open_group(str(store), mode="r")
    t0 = time.perf_counter()
    for _ in range(3):
        for s in range(g["frames"].shape[0]):
            np.asarray(g["frames"][s])
    return (time.perf_counter() - t0) / 3


def _trainer_figures(store: Path) -> dict:
    """The trainer's view of a store: every (x_t, x_{t-1}) pair's identity-step error (what
    `ddm-train score` divides by), and one fixed tiny network's loss on the same pairs."""
    import torch
    import zarr

    from trainer.model import ModelConfig
    from trainer.network import DDMNetwork

    g = zarr.open_group(str(store), mode="r")
    F = torch.from_numpy(np.asarray(g["frames"][:]))  # (S, K, V, 3)
    x_t, x_prev = F[:, 1:].reshape(-1, *F.shape[2:]), F[:, :-1].reshape(-1, *F.shape[2:])
    t = torch.arange(1, F.shape[1]).repeat(F.shape[0]).float() / (F.shape[1] - 1)
    torch.manual_seed(0)
    net = DDMNetwork(ModelConfig.from_size("tiny")).eval()
    with torch.no_grad():
        off, _ = net(x_t[:64], t[:64])
        loss = float(((x_t[:64] + off - x_prev[:64]) ** 2).mean())
    return {"identity": float(((x_t - x_prev) ** 2).mean()), "net": loss}


def run() -> list[dict]:
    import torch
    import zarr
    from rich.console import Console

    from data_specs import load_spec
    from pipeline.stages.deform import run_ddk
    from pipeline.stages.normalize import run_normalize
    from pipeline.stages.template import run_template

    torch.set_num_threads(1)
    quiet = Console(quiet=True)
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        spec = load_spec(_spec(tmp, 0))
        run_normalize(spec, console=quiet)
        run_template(spec, console=quiet, device="cpu")
        run_ddk(spec, device="cpu", console=quiet)
        lossless = spec.trajectory_store
        quantized = tmp / "quantized.zarr"
        t0 = time.perf_counter()
        _copy_quantized(lossless, quantized, BITS)
        write_s = time.perf_counter() - t0
        S = int(zarr.open_group(str(lossless), mode="r").attrs["n_shapes"])
        a = np.asarray(zarr.open_group(str(lossless), mode="r")["frames"][:])
        b = np.asarray(zarr.open_group(str(quantized), mode="r")["frames"][:])
        err, bound = float(np.abs(a - b).max()), 2.0 ** -(BITS + 1)
        size_a, size_b = _bytes(lossless), _bytes(quantized)
        read_a, read_b = _read_seconds(lossless), _read_seconds(quantized)
        fa, fb = _trainer_figures(lossless), _trainer_figures(quantized)
    data = f"{S} {'pottery vessels' if POTTERY.is_dir() else 'synthetic blobs'}, 1024 points, {a.shape[1]} frames"
    return [
        {"name": f"store size, quantum 2^-{BITS} vs lossless float32 ({data})", "baseline": "lossless zstd store",
         "baseline_s": None, "ours_s": None, "ratio": size_a / size_b,
         "note": (f"target >= 3x; {size_a / S / 2**10:.0f} vs {size_b / S / 2**10:.0f} KiB/shape (whole store); "
                  f"max coordinate error {err:.3g} (bound {bound:.3g}{', HOLDS' if err <= bound else ', BROKEN'}); "
                  f"writing costs {write_s / S * 1e3:.0f} ms/shape")},
        {"name": "store read, quantized vs lossless (frames of every shape)", "baseline": "lossless store's read",
         "baseline_s": read_a / S, "ours_s": read_b / S, "ratio": read_a / read_b,
         "note": "decode cost of the quantized codecs; the trainer reads far below either rate (bench_pipeline)"},
        {"name": "trainer's figures on the quantized store", "baseline": None, "baseline_s": None, "ours_s": None,
         "ratio": None,
         "note": (f"identity-step error {fb['identity']:.6g} vs {fa['identity']:.6g} (rel. {abs(fb['identity'] / fa['identity'] - 1):.1e}); "
                  f"a fixed tiny net's loss {fb['net']:.6g} vs {fa['net']:.6g} (rel. {abs(fb['net'] / fa['net'] - 1):.1e})")},
    ]


if __name__ == "__main__":
    from bench.__main__ import print_rows

    print_rows(run())
