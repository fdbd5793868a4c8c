"""Two cores as two processes (torch threads lose on this machine): the DDK precompute with
`--jobs 2` against one process, and training under `torchrun --nproc_per_node 2` against one
process at the same global batch, both on the embedded demo family, measured in the same run."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

QUICK = os.environ.get("DDM_BENCH_QUICK") == "1"
ROOT = Path(__file__).resolve().parents[1]


def _spec(tmp: Path, name: str) -> Path:
    path = tmp / f"{name}.toml"
    demo = (ROOT / "data_specs" / "specs" / "demo.toml").read_text()
    demo = demo.replace('output = "runs/demo"', f'output = "{tmp / name}"')
    # the demo's whole family: since the compiled DDK path, 24 shapes took about 2 s and the
    # child's start-up decided the ratio (0.69x on 2026-12-24)
    demo = demo.replace("count = 96", f"count = {8 if QUICK else 96}")
    demo = demo.replace("average_steps = 400", "average_steps = 40")
    path.write_text(demo)
    return path


def _median_rate(metrics: Path) -> float:
    rates = [json.loads(line)["samples_per_s"] for line in metrics.read_text().splitlines() if line.strip()]
    return float(np.median(rates[1:] if len(rates) > 2 else rates))  # the first window holds start-up


def run() -> list[dict]:
    import zarr
    from rich.console import Console

    from data_specs import load_spec
    from pipeline.stages.deform import run_ddk_jobs
    from pipeline.stages.normalize import run_normalize
    from pipeline.stages.template import run_template

    quiet = Console(quiet=True)
    rows = []
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        seconds, frames = {}, {}
        for jobs in (1, 2):
            spec = load_spec(_spec(tmp, f"jobs{jobs}"))
            run_normalize(spec, console=quiet)
            run_template(spec, console=quiet, device="cpu")
            t0 = time.perf_counter()
            run_ddk_jobs(spec, jobs, device="cpu", console=quiet)
            seconds[jobs] = time.perf_counter() - t0
            frames[jobs] = np.asarray(zarr.open_group(str(spec.trajectory_store), mode="r")["frames"][:])
        S = frames[1].shape[0]
        rows.append({"name": f"DDK precompute, --jobs 2 vs 1 process ({S} demo shapes, 512 points, 200 steps)",
                     "baseline": "one process", "baseline_s": seconds[1] / S, "ours_s": seconds[2] / S,
                     "ratio": seconds[1] / seconds[2],
                     "note": (f"target > 1x; wall {seconds[1]:.1f} vs {seconds[2]:.1f} s incl. the child's start-up; "
                              f"stores identical: {np.array_equal(frames[1], frames[2])}")})

        spec_path = tmp / "jobs1.toml"
        steps = 60 if QUICK else 200
        common = ["fit", str(spec_path), "--device", "cpu", "--max-steps", str(steps), "--log-every", "20",
                  "--prior-steps", "1", "--checkpoint-every", str(steps)]
        env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK")}
        runs = {}
        for name, command in (
            ("one", [sys.executable, "-m", "trainer", *common, "--batch-size", "16", "--output", str(tmp / "one")]),
            ("ddp", [str(Path(sys.executable).with_name("torchrun")), "--standalone", "--nproc_per_node", "2",
                     "-m", "trainer", *common, "--batch-size", "8", "--output", str(tmp / "ddp")]),
        ):
            t0 = time.perf_counter()
            done = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True)
            if done.returncode != 0:
                raise RuntimeError(f"{name}: {done.stdout[-2000:]}{done.stderr[-2000:]}")
            runs[name] = (time.perf_counter() - t0, _median_rate(tmp / name / "metrics.jsonl"))
        (wall1, rate1), (wall2, rate2) = runs["one"], runs["ddp"]
        rows.append({"name": f"training, torchrun 2 processes x batch 8 vs 1 process x batch 16 (tiny, {steps} steps)",
                     "baseline": "one process", "baseline_s": 1 / rate1, "ours_s": 1 / rate2, "ratio": rate2 / rate1,
                     "note": (f"target > 1x; median {rate2:.1f} vs {rate1:.1f} samples/s; whole command "
                              f"{wall2:.0f} vs {wall1:.0f} s ({wall1 / wall2:.2f}x, start-up and prior fit included)")})
    return rows


if __name__ == "__main__":
    from bench.__main__ import print_rows

    print_rows(run())
