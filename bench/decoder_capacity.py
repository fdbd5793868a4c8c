"""Can the regressor even memorise a few shapes? The decoder's capacity, apart from data and prior.

    python -m bench.decoder_capacity runs/pottery_cpu/trajectories.zarr [--shapes 16] [--steps 400]
        [--loss set|data_end] [--point-encoding xyz|fourier] [--model-size tiny]

Trains the latent model (encoder + phi, one step out of the template, as the shipped one-step
recipe samples) on a fixed, seeded set of training shapes, every batch all of them, and prints the
mean chamfer of its predictions to their own target points every 50 steps, beside the template's
and the DDK data ends' (the floor a perfect imitator of the kernel reaches). A generator cannot
cover held-out shapes better than it reconstructs the shapes it memorises here.

``--decoder mlp`` swaps phi for a plain per-point MLP on (Fourier features of the template point,
z), three hidden layers of 256 (a FoldingNet-style decoder): a yardstick for phi's architecture.

``--loss set``: the chamfer to the target points alone; ``data_end``: the recipe's per-point error
to the DDK data end plus 4x its chamfer.

``--train-points N``: each step trains on a random N of the template's points (the same indices in
the template and the data ends, a random N of the target points for the encoder and the set
term), so a step costs less; the printed figure is always the full-resolution prediction's. Compare
runs at equal seconds, not equal steps.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
import zarr
from torch import nn

from trainer.ceilings import data_ends, replayed_training_shapes
from trainer.metrics import chamfer_distance
from trainer.model import ModelConfig, fourier_features, fourier_width
from trainer.network import DDMNetwork
from trainer.schedules import set_chamfer

_SCALE = 0.05  # units of phi's output (store units): keeps the offsets O(1)


class PointMLP(nn.Module):
    """offset (B, N, 3) = MLP([fourier_features(x), z]) per point: x (B, N, 3), t unused, z (B, D)."""

    def __init__(self, latent_dim: int, hidden: int = 256):
        super().__init__()
        width = fourier_width() + latent_dim
        self.mlp = nn.Sequential(nn.Linear(width, hidden), nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU(),
                                 nn.Linear(hidden, hidden), nn.SiLU(), nn.Linear(hidden, 3))

    def forward(self, x: torch.Tensor, t: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return self.mlp(torch.cat([fourier_features(x), z.unsqueeze(1).expand(-1, x.shape[1], -1)], -1))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("store")
    parser.add_argument("--shapes", type=int, default=16, help="training shapes memorised (a seeded random subset)")
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--loss", choices=("set", "data_end"), default="set")
    parser.add_argument("--point-encoding", choices=("xyz", "fourier"), default="xyz")
    parser.add_argument("--model-size", default="tiny")
    parser.add_argument("--decoder", choices=("phi", "mlp"), default="phi",
                        help="phi (the project's regressor) or mlp (a per-point MLP yardstick)")
    parser.add_argument("--latent-dim", type=int, default=16)
    parser.add_argument("--lr", type=float, default=3e-3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--kl-weight", type=float, default=1e-3, help="weight of KL(q(z|x) || N(0, I))")
    parser.add_argument("--posterior", choices=("sample", "mean"), default="sample",
                        help="z drawn from q(z|x) (training as fit does) or its mean (a plain autoencoder)")
    parser.add_argument("--train-points", type=int, default=0,
                        help="train each step on a random subset of this many points (0 = all)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)

    points, rows = replayed_training_shapes(args.store, args.shapes, args.seed)
    ends = data_ends(args.store, rows)
    template = np.asarray(zarr.open_group(args.store, mode="r")["template_vertices"][:], dtype=np.float32)
    print(f"{len(points)} training shapes; chamfer to their own points: template "
          f"{np.mean([chamfer_distance(template, p) for p in points]):.5f}, DDK data ends "
          f"{np.mean([chamfer_distance(e, p) for e, p in zip(ends, points)]):.5f}")
    x_data, x_end = torch.from_numpy(points), torch.from_numpy(ends)
    x = torch.from_numpy(template).expand(len(points), -1, -1)
    t = torch.ones(len(points))
    net = DDMNetwork(ModelConfig.from_size(args.model_size, "latent", args.latent_dim,
                                           point_encoding=args.point_encoding), "normal")
    if args.decoder == "mlp":
        net.regressor = PointMLP(args.latent_dim)
    optimizer = torch.optim.AdamW(net.parameters(), lr=args.lr)
    start, evaluating = time.perf_counter(), 0.0
    subset = torch.Generator().manual_seed(args.seed + 1)
    V, M = x.shape[1], x_data.shape[1]
    for step in range(1, args.steps + 1):
        xs, ends_s, data_s = x, x_end, x_data
        if 0 < args.train_points < V:
            idx = torch.randperm(V, generator=subset)[:args.train_points]
            xs, ends_s = x[:, idx], x_end[:, idx]
            data_s = x_data[:, torch.randperm(M, generator=subset)[:args.train_points]]
        z, kl = net.encode(data_s, sample=args.posterior == "sample")
        pred = xs + _SCALE * net.regressor(xs, t, z)
        if args.loss == "set":
            loss = set_chamfer(pred, data_s)
        else:
            loss = (pred - ends_s).square().sum(-1).mean(-1) + 4.0 * set_chamfer(pred, ends_s)
        loss = loss.mean() / _SCALE**2 + args.kl_weight * kl.mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if step % 50 == 0 or step == args.steps:
            t_eval = time.perf_counter()
            with torch.no_grad():  # always at full resolution, from the full target cloud
                z, _ = net.encode(x_data, sample=False)
                own = float(set_chamfer(x + _SCALE * net.regressor(x, t, z), x_data).mean())
            print(f"step {step}: chamfer to own points {own:.5f} ({t_eval - start - evaluating:.0f} s training)",
                  flush=True)
            evaluating += time.perf_counter() - t_eval


if __name__ == "__main__":
    main()
