"""Precompute throughput (shapes/minute) for the paper's point-cloud and mesh configurations,
the store's bytes per shape and compression ratio, and the reader's throughput against what
the trainer consumes (measured in the same run)."""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

QUICK = os.environ.get("DDM_BENCH_QUICK") == "1"


def _spec(tmp: Path, kind: str, steps: int) -> Path:
    if kind == "pointcloud":
        body = f"""
[experiment]
task = "pointcloud"
output = "{tmp / kind}"
[source]
path = "synthetic:blobs"
count = 4
[normalize]
n_points = 2048
[template]
n_vertices = 2048
average_steps = 20
[ddk]
steps = {steps}
interval = {steps // 10}
batch_size = 4
"""
    else:
        body = f"""
[experiment]
task = "mesh"
output = "{tmp / kind}"
[source]
path = "synthetic:blobs"
count = 1
[normalize]
convention = "unit_sphere"
n_points = 10000
[template]
kind = "sphere"
n_vertices = 5000
[ddk]
steps = {steps}
interval = {50 if steps % 50 == 0 else steps // 10}
lambda_e = 0.8
lambda_n = 0.01
lambda_l = 0.15
laplacian_reference = "template"
batch_size = 1
"""
    path = tmp / f"{kind}.toml"
    path.write_text(body)
    return path


def run() -> list[dict]:
    import torch
    from rich.console import Console

    from data_specs import load_spec
    from pipeline.inspect_store import describe
    from pipeline.stages.deform import run_ddk
    from pipeline.stages.normalize import run_normalize
    from pipeline.stages.template import run_template

    torch.set_num_threads(1)
    quiet = Console(quiet=True)
    rows = []
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for kind, full_steps in (("pointcloud", 500), ("mesh", 2000)):
            steps = full_steps // (10 if QUICK else (1 if kind == "pointcloud" else 4))
            spec = load_spec(_spec(tmp, kind, steps))
            run_normalize(spec, console=quiet)
            run_template(spec, console=quiet, device="cpu")
            t0 = time.perf_counter()
            report = run_ddk(spec, device="cpu", console=quiet)
            seconds = (time.perf_counter() - t0) * full_steps / steps  # extrapolated to the paper's steps
            per_min = report.computed / seconds * 60
            d_ = describe(spec.trajectory_store)
            rows.append({
                "name": f"precompute {kind} (paper config, {full_steps} steps)", "baseline_s": None,
                "ours_s": seconds / report.computed, "ratio": None,
                "note": (f"{per_min:.2f} shapes/min ({steps} steps measured, x{full_steps // steps} extrapolated); "
                         f"store {d_['bytes_per_shape'] / 2**10:.0f} KiB/shape at these K, compression {d_['compression_ratio']:.2f}x"),
            })
            if kind == "pointcloud":
                rows.append(_reader_vs_trainer(spec.trajectory_store))
    return rows


def _reader_vs_trainer(store: Path) -> dict:
    import torch
    from torch.utils.data import DataLoader

    from trainer.data import TrajectoryPairs
    from trainer.model import ModelConfig
    from trainer.network import DDMNetwork

    data = TrajectoryPairs([store], split=None, shuffle_buffer=64)
    t0 = time.perf_counter()
    n = 0
    for _ in range(3):
        for batch in DataLoader(data, batch_size=32):
            n += batch["x_t"].shape[0]
    read_rate = n / (time.perf_counter() - t0)
    net = DDMNetwork(ModelConfig.from_size("tiny"))
    opt = torch.optim.AdamW(net.parameters(), lr=1e-4)
    batch = next(iter(DataLoader(data, batch_size=8)))
    t0 = time.perf_counter()
    steps = 3
    for _ in range(steps):
        off, _ = net(batch["x_t"], batch["t"])
        loss = ((batch["x_t"] + off - batch["x_prev"]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    train_rate = steps * 8 / (time.perf_counter() - t0)
    return {"name": "reader vs tiny trainer, 2048 points, 1 thread", "baseline": "tiny trainer's consumption", "baseline_s": 1 / train_rate, "ours_s": 1 / read_rate,
            "ratio": read_rate / train_rate,
            "note": f"target >= 10x; reader {read_rate:.0f} pairs/s vs trainer {train_rate:.1f} samples/s"}


if __name__ == "__main__":
    from bench.__main__ import print_rows

    print_rows(run())
