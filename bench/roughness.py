"""How learnable is a trajectory store? The high-frequency share of the per-point motion.

    python -m bench.roughness runs/demo/trajectories.zarr [--shapes 8] [--k 8]

For every kept interval (frame k -> k-1) it splits each point's displacement into the mean
displacement of its k nearest neighbours (the smooth field a point network can represent) and
the rest, and prints the rest's share of the motion energy, from the template end to the data
end, plus the energy-weighted share over the whole trajectory.
"""

from __future__ import annotations

import argparse

import numpy as np
import zarr
from scipy.spatial import cKDTree

from data_specs import validate_store


def rough_share(frames: np.ndarray, k: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """frames (K, V, 3) -> per-interval rough share (K-1,) and motion energy (K-1,), template end first."""
    shares, energy = [], []
    for j in range(frames.shape[0] - 1, 0, -1):
        x, d = frames[j], frames[j - 1] - frames[j]
        _, nn = cKDTree(x).query(x, k=k + 1)
        rest = d - d[nn[:, 1:]].mean(1)
        e = float((d**2).sum(-1).mean())
        shares.append(float((rest**2).sum(-1).mean()) / max(e, 1e-30))
        energy.append(e)
    return np.array(shares), np.array(energy)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("store")
    parser.add_argument("--shapes", type=int, default=8)
    parser.add_argument("--k", type=int, default=8)
    args = parser.parse_args()
    info = validate_store(args.store)
    g = zarr.open_group(args.store, mode="r")
    shares, energies = [], []
    for s in np.flatnonzero(info.complete)[: args.shapes]:
        sh, en = rough_share(np.asarray(g["frames"][s]), args.k)
        shares.append(sh)
        energies.append(en)
    sh, en = np.mean(shares, 0), np.mean(energies, 0)
    print("rough share per interval (template -> data):", np.round(sh, 2).tolist())
    print(f"energy-weighted rough share: {float((sh * en).sum() / en.sum()):.3f}")


if __name__ == "__main__":
    main()
