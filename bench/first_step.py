"""Can the latent model learn the first reverse step? A diagnostic for DDK stores.

    python -m bench.first_step runs/demo/trajectories.zarr [--steps 200] [--kl-weight 1e-3]

With a data-driven average template, every shape's trajectory starts at the same point cloud and
the mean first step is about zero, so the first step (template -> frame K-2) can only be
predicted through the latent z of the target shape.  This trains the tiny latent network on
those pairs of the training split alone and prints its error relative to the identity step
(1 = learned nothing).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
import zarr

from data_specs import SPLITS, validate_store
from trainer.model import ModelConfig
from trainer.network import DDMNetwork


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("store")
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--kl-weight", type=float, default=1e-3)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    info = validate_store(args.store)
    g = zarr.open_group(args.store, mode="r")
    shapes = np.flatnonzero(info.complete & (info.split == SPLITS["train"]))
    K = info.n_frames
    x_t = torch.tensor(np.stack([g["frames"][s, K - 1] for s in shapes]))
    x_prev = torch.tensor(np.stack([g["frames"][s, K - 2] for s in shapes]))
    target = torch.tensor(np.asarray(g["target_points"][:])[shapes])
    scale = float((x_prev - x_t).pow(2).mean().sqrt())
    torch.manual_seed(args.seed)
    net = DDMNetwork(ModelConfig.from_size("tiny", "latent"))
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=1e-6)
    t = torch.ones(args.batch)
    gen = torch.Generator().manual_seed(args.seed)
    window, t0 = [], time.perf_counter()
    print(f"{len(shapes)} training shapes, first step RMS {scale:.4g} per coordinate")
    for step in range(1, args.steps + 1):
        idx = torch.randint(0, len(shapes), (args.batch,), generator=gen)
        phi, kl = net(x_t[idx], t, target[idx])
        offset = scale * phi  # the paper rule's offset (trainer.schedules.PaperStep)
        loss = ((x_t[idx] + offset - x_prev[idx]) ** 2).sum(-1).mean()
        identity = ((x_t[idx] - x_prev[idx]) ** 2).sum(-1).mean()
        opt.zero_grad()
        (loss / scale**2 + args.kl_weight * kl.mean()).backward()
        opt.step()
        window.append(float((loss / identity).detach()))
        if step % 25 == 0 or step == args.steps:
            print(f"step {step:5d}  error / identity {np.mean(window):.3f}  kl {float(kl.mean().detach()):.2f}  "
                  f"{time.perf_counter() - t0:.0f} s")
            window = []


if __name__ == "__main__":
    main()
