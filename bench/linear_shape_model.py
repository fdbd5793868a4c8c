"""How far does a linear shape model of the DDK data ends go?  The yardstick behind the basis pathway.

    python -m bench.linear_shape_model runs/pottery_cpu/trajectories.zarr [--dims 8 16 32 64] [--split test]

The DDK gives every shape as a displacement of the template's vertices (its data end).  This fits
PCA to the training shapes' displacements (no network, no training) and scores, against the
`--split` shapes with the PointFlow CD metrics (MMD-CD, COV-CD, 1-NNA-CD, shape_bbox):

* ``projection``: the split's own data ends projected on the top D directions (a linear decoder
  with a perfect encoder);
* ``gaussian``: as many shapes drawn from a Gaussian over the training shapes' D coefficients
  (a linear generator: probabilistic PCA);

beside the training shapes replayed as samples (the data's own ceiling).  A linear model that
covers the held-out shapes better than a trained decoder reconstructs them says where the network
should start: that is what ``latent_pathway = "basis"`` does (:class:`trainer.model.VertexBasis`).
"""

from __future__ import annotations

import argparse

import numpy as np

from data_specs import TrajectoryStore
from trainer.ceilings import replayed_training_shapes
from trainer.metrics import chamfer_distance, compute_all_metrics


def _row(name: str, clouds: np.ndarray, refs: np.ndarray, own: np.ndarray | None, workers: int) -> str:
    r = compute_all_metrics(clouds, refs, normalization="shape_bbox", emd="none", workers=workers)
    mine = "-" if own is None else f"{np.mean([chamfer_distance(a, b) for a, b in zip(clouds, own)]):.5f}"
    return (f"| {name} | {r['MMD-CD'] * 1e3:.2f} | {r['COV-CD'] * 100:.1f} | {r['1-NNA-CD'] * 100:.1f} | {mine} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("store")
    parser.add_argument("--dims", type=int, nargs="+", default=[8, 16, 32, 64])
    parser.add_argument("--split", default="test", help="the held-out split scored (val or test)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the Gaussian draws")
    parser.add_argument("--replay-seed", type=int, default=1, help="seed of the replayed training subset (score's)")
    parser.add_argument("--threads", type=int, default=1, help="threads of the metrics' KD-tree queries")
    args = parser.parse_args()

    store = TrajectoryStore(args.store)
    template = store.template_vertices.astype(np.float64)
    train, held = store.shapes("train"), store.shapes(args.split)
    if len(train) < 2 or not len(held):
        raise SystemExit(f"{args.store}: needs >= 2 complete training shapes and some {args.split} shapes")
    refs = store.targets(held)
    flat = (store.data_ends(train).astype(np.float64) - template).reshape(len(train), -1)
    mean = flat.mean(axis=0)
    _, sing, vt = np.linalg.svd(flat - mean, full_matrices=False)
    held_flat = (store.data_ends(held).astype(np.float64) - template).reshape(len(held), -1)
    rng = np.random.default_rng(args.seed)
    print(f"{len(train)} training shapes, {len(held)} {args.split} shapes; variance explained by the top "
          + ", ".join(f"{d}: {np.sum(sing[:d] ** 2) / np.sum(sing ** 2):.3f}" for d in args.dims))
    print("| model | MMD-CD (x10^3) | COV-CD (%) | 1-NNA-CD (%) | chamfer to own shape |")
    print("|---|---:|---:|---:|---:|")
    replayed, _ = replayed_training_shapes(store, len(refs), args.replay_seed)
    print(_row(f"{len(replayed)} training shapes replayed", replayed, refs, None, args.threads), flush=True)
    for d in args.dims:
        basis = vt[:d]
        projected = mean + (held_flat - mean) @ basis.T @ basis
        print(_row(f"projection, D = {d}", (template + projected.reshape(len(held), -1, 3)), refs, refs, args.threads),
              flush=True)
        coefficients = (flat - mean) @ basis.T
        chol = np.linalg.cholesky(np.cov(coefficients.T) + 1e-12 * np.eye(d))
        drawn = mean + (rng.standard_normal((len(refs), d)) @ chol.T) @ basis
        print(_row(f"gaussian, D = {d}", template + drawn.reshape(len(refs), -1, 3), refs, None, args.threads),
              flush=True)


if __name__ == "__main__":
    main()
