"""Can a point-cloud encoder produce the basis coefficients?  The measurement behind `latent_codes`.

    python -m bench.code_regression runs/pottery_cpu/trajectories.zarr [--dim 32] [--steps 1500] [--split test]

The basis pathway decodes z through the principal directions of the training data ends
(:mod:`trainer.shape_basis`), so the codes it needs are each shape's standardised coefficients on
those directions.  This trains the encoder a latent model would use (the tiny PointNet,
:class:`trainer.latent.PointNetEncoder`) to regress them from the shapes' target points, by plain
supervised regression (AdamW, batches of 32 training shapes), and prints, every 100 steps, the
squared error summed over z on the training shapes and on the `--split` shapes beside the
variance it should explain (the coefficients' total variance on that split), and the fraction
explained per coordinate for the first four.  What it leaves unexplained on held-out shapes is
what ``latent_codes = "encoder"`` loses and ``"projection"`` (the exact projection of the data
end) does not.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from data_specs import TrajectoryStore
from trainer.latent import PointNetEncoder
from trainer.shape_basis import fit_shape_basis


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("store")
    parser.add_argument("--dim", type=int, default=32, help="coefficients regressed (the latent size)")
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--split", default="test", help="the held-out split scored (val or test)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)

    store = TrajectoryStore(args.store)
    train, held = store.shapes("train"), store.shapes(args.split)
    ends = store.data_ends(train)
    basis = fit_shape_basis(ends, store.template_vertices, args.dim)
    codes = basis.coefficients(torch.from_numpy(ends).double()).float()
    held_codes = basis.coefficients(torch.from_numpy(store.data_ends(held)).double()).float()
    points, held_points = torch.from_numpy(store.targets(train)), torch.from_numpy(store.targets(held))
    variance = held_codes.var(0, unbiased=False)
    print(f"{len(train)} training and {len(held)} {args.split} shapes; {basis.axes.shape[0]} coefficients; "
          f"{args.split} coefficients' total variance {float(variance.sum()):.2f} (training: "
          f"{float(codes.var(0, unbiased=False).sum()):.2f})")
    print(f"| step | train error | {args.split} error | {args.split} explained, coordinates 1-4 |")
    print("|---:|---:|---:|---|")
    encoder = PointNetEncoder(args.dim, (3, 64, 128, 256))
    optimizer = torch.optim.AdamW(encoder.parameters(), lr=args.lr)
    rng = torch.Generator().manual_seed(args.seed)
    for step in range(args.steps + 1):
        if step % 100 == 0:
            with torch.no_grad():
                train_error = float((encoder(points)[0] - codes).square().sum(-1).mean())
                per_coordinate = (encoder(held_points)[0] - held_codes).square().mean(0)
            explained = ", ".join(f"{float(x):.2f}" for x in (1 - per_coordinate / variance)[:4])
            print(f"| {step} | {train_error:.2f} | {float(per_coordinate.sum()):.2f} | {explained} |", flush=True)
        if step == args.steps:
            break
        rows = torch.randint(0, len(points), (32,), generator=rng)
        loss = (encoder(points[rows])[0] - codes[rows]).square().sum(-1).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()


if __name__ == "__main__":
    main()
