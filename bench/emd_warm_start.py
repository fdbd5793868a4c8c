"""How much would good dual potentials speed up the exact EMD? A diagnostic for the EMD set at 2048 points.

    python -m bench.emd_warm_start [--pairs 3] [--points 2048]

On pairs of shared pottery test vessels (shape_bbox-normalised, as the metrics see them) it
times scipy's exact assignment on the Euclidean cost matrix C, computes the optimal dual
potentials (u, v) of that assignment (Bellman-Ford on its residual graph), and times the same
solver on the reduced costs C - u_i - v_j, whose optimal assignment is the same, first with the
exact potentials and then with potentials perturbed by Gaussian noise of a few scales (each made
feasible again by a c-transform). The exact EMD is checked to agree every time. The figure that
matters is how the time grows with the noise: a cheap estimate of the potentials within that
noise would make the exact EMD that much faster.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

from trainer.metrics import normalize_clouds

from .bench_mesh import SHARED

POTTERY_TEST = SHARED / "pointclouds" / "pottery" / "test"


def pottery_clouds(n: int, points: int) -> np.ndarray | None:
    """The first n shared pottery test vessels (first `points` points each), shape_bbox-normalised;
    None when the shared data is absent."""
    files = sorted(POTTERY_TEST.glob("*.npy"))[:n]
    if len(files) < n:
        return None
    return normalize_clouds(np.stack([np.load(f)[:points] for f in files]).astype(np.float64), "shape_bbox")


def optimal_duals(C: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Dual potentials (u, v) with u_i + v_j <= C_ij, equality on the optimal assignment (rows, cols):
    shortest-path potentials of the residual graph, by Bellman-Ford rounds (dense, vectorised)."""
    n = len(C)
    col_of_row = np.empty(n, dtype=np.int64)
    col_of_row[rows] = cols
    matched = C[np.arange(n), col_of_row]
    d_row, d_col = np.zeros(n), np.zeros(n)
    for _ in range(10 * n):
        new_col = np.minimum(d_col, (d_row[:, None] + C).min(0))
        new_row = np.minimum(d_row, new_col[col_of_row] - matched)
        if np.array_equal(new_col, d_col) and np.array_equal(new_row, d_row):
            return -d_row, d_col
        d_row, d_col = new_row, new_col
    raise RuntimeError("Bellman-Ford did not settle: the assignment is not optimal")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--points", type=int, default=2048)
    args = ap.parse_args()
    clouds = pottery_clouds(2 * args.pairs, args.points)
    if clouds is None:
        raise SystemExit(f"needs {POTTERY_TEST} (the shared data; DDM_SHARED_DATA points elsewhere)")
    rng = np.random.default_rng(0)
    for p in range(args.pairs):
        a, b = clouds[p], clouds[p + args.pairs]
        C = cdist(a, b)
        t0 = time.perf_counter()
        rows, cols = linear_sum_assignment(C)
        raw = time.perf_counter() - t0
        exact = C[rows, cols].mean()
        u, v = optimal_duals(C, rows, cols)
        line = [f"pair {p}: EMD {exact:.5f}, exact assignment {raw:.2f} s"]
        for noise in (0.0, 1e-3, 1e-2):
            un = u + rng.normal(0.0, noise, len(u)) if noise else u
            vn = (C - un[:, None]).min(0)  # c-transform: feasible again
            t0 = time.perf_counter()
            r2, c2 = linear_sum_assignment(C - un[:, None] - vn[None, :])
            warm = time.perf_counter() - t0
            if abs(C[r2, c2].mean() - exact) > 1e-12:
                raise AssertionError("the reduced problem must have the same optimum")
            line.append(f"duals +N(0, {noise:g}): {warm:.3f} s ({raw / warm:.0f}x)")
        print("; ".join(line), flush=True)


if __name__ == "__main__":
    main()
