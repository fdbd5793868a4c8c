"""Our EMD against the one in the peers' published tables, on the same clouds.

    python -m bench.peer_emd [--pairs 8] [--set 10] [--points 2048]

PointFlow (Yang et al. 2019) and DPM3D (Luo & Hu 2021) printed their EMD figures with
``approxmatch`` (Fan et al. 2017's CUDA kernel): not the optimal matching but an annealed soft
matching whose ``match_cost / N`` lies above the exact EMD (it is the cost of a transport plan,
except for the little mass its last pass leaves unmatched). Ours (``--emd approx``)
is the exact EMD within a certified 1% (``--emd exact``: exactly). This script re-implements
approxmatch in numpy from its published algorithm (below) and prints, on the same clouds,
normalised as the protocol normalises them (``shape_bbox``, the bounding box into [-1, 1]^3):

1. per pair: exact EMD, ours, approxmatch, and approxmatch / exact;
2. for a set of ``--set`` samples x ``--set`` references: MMD-EMD, COV-EMD and 1-NNA-EMD from
   either matrix, so that a user can place our numbers next to published ones.

Clouds: the shared pottery test vessels when present (DDM_SHARED_DATA), else the synthetic
ellipsoids and boxes of bench/bench_metrics.py.

approxmatch, as PointFlow's and DPM3D's evaluation code runs it (``metrics/.../approxmatch.cu``):
masses 1 on both sides (equal sizes); for levels ``lambda = -4^j``, j = 7, 6, ..., -1 (9 passes,
without the original kernel's final lambda = 0 pass), each pass spreads every left point's
remaining mass over the right points with weights ``exp(lambda |x_k - y_l|^2) * remainR_l``,
caps every right point at its remaining mass, and subtracts what was matched from both sides;
the cost is ``sum_kl P_kl |x_k - y_l|``, divided by N in ``emd_approx``. The reference cloud is
the first argument (``M_rs[r, s] = emd_approx(ref_r, sample_s)``).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.spatial.distance import cdist

from trainer import emd as E
from trainer import metrics as M

from .bench_metrics import _mixed
from .emd_warm_start import pottery_clouds

PEER_LEVELS = tuple(-(4.0**j) for j in range(7, -2, -1))  # PointFlow / DPM3D: 9 passes


def approxmatch_emd(x: np.ndarray, y: np.ndarray, levels: tuple[float, ...] = PEER_LEVELS) -> float:
    """approxmatch's match cost of clouds x (N, 3) and y (N, 3) over N (length units), float64.

    ``levels``: the annealing exponents (default: PointFlow's and DPM3D's 9). Every pass is the
    published update: W = exp(level * d^2) * remainR, rows scaled to remainL, columns capped at
    remainR, then both remainders reduced by what W matched.
    """
    if x.shape != y.shape:
        raise ValueError(f"approxmatch here needs equal-size clouds, got {x.shape} and {y.shape}")
    d2 = cdist(x, y, "sqeuclidean")
    d = np.sqrt(d2)
    remain_l = np.ones(len(x))
    remain_r = np.ones(len(y))
    cost = 0.0
    for level in levels:
        w = np.exp(level * d2) * remain_r[None, :]
        w *= (remain_l / (1e-9 + w.sum(1)))[:, None]
        w *= np.minimum(remain_r / (1e-9 + w.sum(0)), 1.0)[None, :]
        remain_l = np.maximum(remain_l - w.sum(1), 0.0)
        remain_r = np.maximum(remain_r - w.sum(0), 0.0)
        cost += float((w * d).sum())
    return cost / len(x)


def _clouds(n: int, points: int) -> tuple[np.ndarray, str]:
    pots = pottery_clouds(n, points)
    if pots is not None:
        return pots, "shared pottery test vessels"
    return M.normalize_clouds(_mixed(n, points, seed=3)), "synthetic ellipsoids and boxes (no shared data)"


def _set_metrics(D: np.ndarray, s: int) -> tuple[float, float, float]:
    ss, rr, sr = D[:s, :s], D[s:, s:], D[:s, s:]
    return M.mmd(sr), M.coverage(sr), M.one_nn_accuracy(ss, rr, sr)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", type=int, default=8, help="pairs of the per-pair table")
    ap.add_argument("--set", type=int, default=10, help="samples = references of the set table (0 = skip)")
    ap.add_argument("--points", type=int, default=2048)
    args = ap.parse_args()
    need = max(2 * args.pairs, 2 * args.set)
    clouds, what = _clouds(need, args.points)
    print(f"clouds: {what}, {args.points} points, shape_bbox-normalised")
    print(f"{'pair':>4}  {'exact':>8}  {'ours':>8}  {'ours/exact':>10}  {'approxmatch':>11}  {'approxmatch/exact':>17}")
    ratios = []
    for p in range(args.pairs):
        ref, sample = clouds[p], clouds[p + args.pairs]
        exact = E.emd_exact(ref, sample)
        ours = float(E.pairwise_emd(ref[None], sample[None])[0, 0])
        peer = approxmatch_emd(ref, sample)
        ratios.append(peer / exact)
        print(f"{p:>4}  {exact:8.5f}  {ours:8.5f}  {ours / exact:10.5f}  {peer:11.5f}  {peer / exact:17.3f}")
    print(f"approxmatch / exact: mean {np.mean(ratios):.3f}, range {min(ratios):.3f}-{max(ratios):.3f}")
    if args.set:
        s = args.set
        both = clouds[:2 * s]
        t0 = time.perf_counter()
        ours = E.pairwise_emd(both, threads=2)
        t_ours = time.perf_counter() - t0
        t0 = time.perf_counter()
        peer = np.zeros_like(ours)
        for i in range(2 * s):
            for j in range(i + 1, 2 * s):
                # the reference as the first argument, as the peers' matrix does; within a set
                # the lower index goes first
                first, second = (j, i) if (i < s <= j) else (i, j)
                peer[i, j] = peer[j, i] = approxmatch_emd(both[first], both[second])
        t_peer = time.perf_counter() - t0
        mo, mp = _set_metrics(ours, s), _set_metrics(peer, s)
        print(f"\nset of {s} samples x {s} references (the first {s} clouds are the samples):")
        print(f"{'EMD':>12}  {'MMD-EMD':>8}  {'COV-EMD':>8}  {'1-NNA-EMD':>9}  {'seconds':>7}")
        print(f"{'ours':>12}  {mo[0]:8.5f}  {mo[1]:8.2f}  {mo[2]:9.2f}  {t_ours:7.1f}")
        print(f"{'approxmatch':>12}  {mp[0]:8.5f}  {mp[1]:8.2f}  {mp[2]:9.2f}  {t_peer:7.1f}")
        print(f"MMD-EMD approxmatch / ours: {mp[0] / mo[0]:.3f}")


if __name__ == "__main__":
    main()
