"""Training samples/s for the tiny and paper sizes (1 and 2 threads), sampling seconds per shape
for 10 steps, DDK (10 steps) vs GDK (100 steps) sampling time at equal network, peak memory."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

QUICK = os.environ.get("DDM_BENCH_QUICK") == "1"


def run_case(size: str, threads: int) -> dict:
    import resource

    import torch

    from trainer.model import ModelConfig
    from trainer.network import DDMNetwork

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    B, N = (4, 2048) if size == "paper" else (8, 2048)
    net = DDMNetwork(ModelConfig.from_size(size))
    opt = torch.optim.AdamW(net.parameters(), lr=1e-4)
    x = torch.randn(B, N, 3) * 0.3
    t = torch.rand(B)
    steps = 2 if (QUICK or size == "paper") else 5

    def one():
        off, _ = net(x, t)
        loss = (off - 0.01).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()

    one()  # warm-up
    t0 = time.perf_counter()
    for _ in range(steps):
        one()
    train_rate = steps * B / (time.perf_counter() - t0)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if size != "tiny":  # sampling is timed on the tiny model only (the paper size takes minutes here)
        return {"train_rate": train_rate, "peak_mib": peak}
    with torch.no_grad():
        from trainer.gdk import GaussianSchedule
        from trainer.sample import reverse
        from trainer.schedules import GaussianStep, PaperStep

        net.eval()
        gen = torch.Generator().manual_seed(0)
        xs = torch.randn(16, N, 3) * 0.3
        ddk_rule = PaperStep(xs[0], list(range(11)), 10, beta=0.0, scale=1.0)
        t0 = time.perf_counter()
        reverse(net, ddk_rule, xs, None, gen)
        ddk = (time.perf_counter() - t0) / 16
        gdk_rule = GaussianStep(N, GaussianSchedule(steps=100))
        t0 = time.perf_counter()
        reverse(net, gdk_rule, gdk_rule.start(4, gen, "cpu"), None, gen)
        gdk = (time.perf_counter() - t0) / 4
    return {"train_rate": train_rate, "sample_s_per_shape_10": ddk, "gdk_s_per_shape_100": gdk, "peak_mib": peak}


def _sub(size: str, threads: int) -> dict:
    out = subprocess.run([sys.executable, "-m", "bench.bench_train", "--case", size, str(threads)],
                         check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def run() -> list[dict]:
    rows = []
    tiny1 = None
    for size in ("tiny", "paper"):
        one = None
        for threads in (1, 2):
            r = _sub(size, threads)
            tiny1 = tiny1 or r
            one = one or r
            # 2 threads against the same model on 1; the paper model on 1 thread against the tiny one
            if threads == 2:
                base, base_name = one, f"{size}, 1 thread"
            elif size != "tiny":
                base, base_name = tiny1, "tiny, 1 thread (a smaller model: the cost of the paper's width)"
            else:
                base, base_name = None, ""
            rows.append({
                "name": f"train step, {size}, 2048 points, {threads} thread(s)", "baseline": base_name,
                "baseline_s": None if base is None else 1 / base["train_rate"],
                "ours_s": 1 / r["train_rate"], "ratio": None if base is None else r["train_rate"] / base["train_rate"],
                "note": (f"{r['train_rate']:.1f} samples/s; "
                         + (f"sampling 10 steps {r['sample_s_per_shape_10']:.3f} s/shape; " if "sample_s_per_shape_10" in r else "")
                         + f"peak RSS {r['peak_mib']:.0f} MiB"),
            })
    # DDK samples in 10 network evaluations, GDK (DPM3D) in 100: the ratio at equal network.
    ddk, gdk = tiny1["sample_s_per_shape_10"], tiny1["gdk_s_per_shape_100"]
    rows.append({"name": "sampling per shape, DDK 10 steps vs GDK 100 steps (tiny, 1 thread)",
                 "baseline": "GDK (DDPM) 100 steps, same network", "baseline_s": gdk,
                 "ours_s": ddk, "ratio": gdk / ddk, "note": "same network; DDK batch 16, GDK batch 4"})
    return rows


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "--case":
        print(json.dumps(run_case(sys.argv[2], int(sys.argv[3]))))
    else:
        from bench.__main__ import print_rows

        print_rows(run())
