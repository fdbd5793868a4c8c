"""Generation metrics (trainer.metrics, trainer.emd) against the rate of the peers' code, same run.

1. CD metric set (MMD, COV, 1-NNA, JSD) for 100 samples x 100 references of 2048 points: ours
   (KD-trees, the symmetric (S+R)^2 matrix) timed in full; the baseline is a naive per-pair
   torch Chamfer (cdist 2048 x 2048 + min, one pair at a time, as PointFlow/DPM3D's CPU path),
   timed on 20 pairs and extrapolated to the S*R + S*S + R*R = 30,000 pairs their code evaluates.
2. EMD metric set with the certified approximation, 100 x 100 shapes of 2048 points (19,900
   pairs), measured in full with the compiled CPU auction on 2 threads (issue 15's goal: under
   15 minutes); the baseline is the exact assignment (PointFlow's CPU EMD is
   linear_sum_assignment) per pair on a few pairs of the set, extrapolated to the same 19,900
   pairs. The note gives the certified bound and the measured error against exact.
3. EMD metric set at a point subsample (``--emd-points N``, N = 256, 512, 1024): the same 10 x 10
   shapes with N of their 2048 points drawn per cloud, the approximation timed over all 190
   pairs and the exact assignment on 8 (the row reports the faster, the note both), extrapolated
   to 100 x 100; the baseline is row 2 (all 2048 points). The note gives the error
   the subsample costs against all 2048 points on those 190 pairs: per-pair relative error of
   EMD, the change of MMD/COV/1-NNA-EMD of the 10 x 10 set, and how many nearest neighbours
   stay the same, so that a user can pick the N that fits a time budget (30 min in issue 5).
4. One EMD pair at 2048 points: emd_exact vs the compiled auction (one thread), random clouds;
   the note adds the torch auction (per pair, pooled).

DDM_BENCH_QUICK=1 shrinks every size (a smoke run of a minute or so).
"""
from __future__ import annotations

import functools
import os
import time

import numpy as np
import torch

from trainer import emd as E
from trainer import metrics as M

QUICK = os.environ.get("DDM_BENCH_QUICK") == "1"


def _shapes(n: int, points: int, kind: str, seed: int) -> np.ndarray:
    """Synthetic shape sets: ellipsoid or box surfaces with random proportions."""
    rng = np.random.default_rng(seed)
    out = np.empty((n, points, 3))
    for s in range(n):
        half = rng.uniform(0.4, 1.0, size=3)
        if kind == "ellipsoid":
            d = rng.normal(size=(points, 3))
            out[s] = d / np.linalg.norm(d, axis=1, keepdims=True) * half
        else:
            areas = np.array([half[1] * half[2], half[0] * half[2], half[0] * half[1]]).repeat(2)
            face = rng.choice(6, size=points, p=areas / areas.sum())
            p = rng.uniform(-1, 1, size=(points, 3)) * half
            axis = face // 2
            p[np.arange(points), axis] = np.where(face % 2 == 0, 1.0, -1.0) * half[axis]
            out[s] = p
    return out


def _mixed(n: int, points: int, seed: int) -> np.ndarray:
    half = n // 2
    return np.concatenate([_shapes(half, points, "ellipsoid", seed),
                           _shapes(n - half, points, "box", seed + 1)])


def _naive_torch_chamfer_rate(clouds: np.ndarray, pairs: int) -> tuple[float, int]:
    """Seconds per pair of the peers' naive path (best of the default and one thread)."""
    X = torch.as_tensor(clouds, dtype=torch.float32)
    best, best_threads = float("inf"), 1
    default = torch.get_num_threads()
    for threads in sorted({1, default}):
        torch.set_num_threads(threads)
        d = torch.cdist(X[0], X[1])  # warm-up
        t0 = time.perf_counter()
        for p in range(pairs):
            d = torch.cdist(X[p % len(X)], X[(p + 1) % len(X)]).square()
            float(d.min(0).values.mean() + d.min(1).values.mean())
        rate = (time.perf_counter() - t0) / pairs
        if rate < best:
            best, best_threads = rate, threads
    torch.set_num_threads(default)
    return best, best_threads


def bench_cd_set() -> dict:
    S = R = 20 if QUICK else 100
    N = 1024 if QUICK else 2048
    samples, refs = _mixed(S, N, seed=1), _mixed(R, N, seed=11)
    t0 = time.perf_counter()
    Xn, Yn = M.normalize_clouds(samples), M.normalize_clouds(refs)
    vals = _set_metrics(M.pairwise_chamfer(np.concatenate([Xn, Yn])), S)
    t_cd = time.perf_counter() - t0
    t1 = time.perf_counter()
    M.jsd_between_point_cloud_sets(Xn, Yn)
    t_jsd = time.perf_counter() - t1
    ours = t_cd + t_jsd
    timed = 20
    rate, threads = _naive_torch_chamfer_rate(Xn, timed)
    peer_pairs = S * R + S * S + R * R
    baseline = rate * peer_pairs + t_jsd
    return {
        "name": f"CD metric set (MMD/COV/1-NNA + JSD), {S}x{R} shapes, {N} points",
        "baseline": "dense torch chamfer per pair (the peers' loop), same JSD",
        "baseline_s": baseline, "ours_s": ours, "ratio": baseline / ours,
        "note": (f"ours measured in full: CD matrix {t_cd:.1f} s ({(S + R) ** 2} directional KD-tree "
                 f"queries) + JSD {t_jsd:.2f} s; baseline EXTRAPOLATED: naive torch cdist+min "
                 f"{rate * 1e3:.1f} ms/pair ({threads} thread(s), timed on {timed} pairs) x "
                 f"{peer_pairs} pairs (S*R + S*S + R*R, as PointFlow's code evaluates; "
                 f"(S+R)^2 = {(S + R) ** 2} would be {(S + R) ** 2 / peer_pairs:.2f}x more) + the "
                 f"same JSD; MMD-CD={vals[0]:.2e}, COV={vals[1]:.2f}, 1-NNA={vals[2]:.2f}"),
    }


S_SUB = 3 if QUICK else 10  # shapes per set of the timed EMD sub-grid
N_EMD = 512 if QUICK else 2048
S_FULL = 20 if QUICK else 100  # shapes per set of the extrapolated EMD set
SUBSAMPLES = (128, 256) if QUICK else (256, 512, 1024)


def _set_metrics(D: np.ndarray, s: int) -> tuple[float, float, float]:
    """MMD, COV, 1-NNA from the distance matrix D of s samples followed by the references."""
    ss, rr, sr = D[:s, :s], D[s:, s:], D[:s, s:]
    return M.mmd(sr), M.coverage(sr), M.one_nn_accuracy(ss, rr, sr)


@functools.lru_cache(maxsize=1)
def _emd_subgrid() -> tuple[np.ndarray, np.ndarray, float, float]:
    """The union of S_SUB samples and S_SUB references at N_EMD points (normalised), its EMD
    matrix with the certified approximation, the certified bound and the seconds it took
    (matrix and metric set); shared by the full-size and the subsample rows."""
    samples, refs = _mixed(S_SUB, N_EMD, seed=2), _mixed(S_SUB, N_EMD, seed=12)
    both = np.concatenate([M.normalize_clouds(samples), M.normalize_clouds(refs)])
    t0 = time.perf_counter()
    D, bound = E.pairwise_emd(both, return_bound=True)
    _set_metrics(D, S_SUB)
    return both, D, bound, time.perf_counter() - t0


EMD_THREADS = 2  # the machine of the README has 2 cores


def bench_emd_set() -> dict:
    """The EMD metric set of S_FULL x S_FULL shapes at N_EMD points, measured in full (the
    compiled auction on EMD_THREADS threads); baselines per pair on a few pairs of the set."""
    S_full, N = S_FULL, N_EMD
    samples, refs = _mixed(S_full, N, seed=2), _mixed(S_full, N, seed=12)
    both = np.concatenate([M.normalize_clouds(samples), M.normalize_clouds(refs)])
    t0 = time.perf_counter()
    D, bound = E.pairwise_emd(both, return_bound=True, threads=EMD_THREADS)
    vals = _set_metrics(D, S_full)
    ours = time.perf_counter() - t0
    n_pairs = len(both) * (len(both) - 1) // 2
    # Exact per pair on a few pairs of the same set: the baseline rate and the error check; the
    # torch auction (the GPU path) on a few pairs, for the CPU speed-up of the compiled one.
    iu = np.triu_indices(len(both), k=1)
    pick = np.linspace(0, n_pairs - 1, 3 if QUICK else 6).astype(int)
    errs, t_ex = [], 0.0
    for p in pick:
        i, j = iu[0][p], iu[1][p]
        t1 = time.perf_counter()
        e = E.emd_exact(both[i], both[j])
        t_ex += time.perf_counter() - t1
        errs.append((D[i, j] - e) / e)
    rate = t_ex / len(pick)
    a = torch.as_tensor(both[iu[0][pick]], dtype=torch.float32)
    b = torch.as_tensor(both[iu[1][pick]], dtype=torch.float32)
    t1 = time.perf_counter()
    E.emd_approx(a, b)
    torch_rate = (time.perf_counter() - t1) / len(pick)
    baseline = rate * n_pairs
    return {
        "name": f"EMD metric set (MMD/COV/1-NNA), {S_full}x{S_full} shapes, {N} points, {EMD_THREADS} threads",
        "baseline": "exact assignment (linear_sum_assignment) per pair",
        "baseline_s": baseline, "ours_s": ours, "ratio": baseline / ours,
        "note": (f"ours MEASURED IN FULL: {n_pairs} pairs ((S+R)(S+R-1)/2) with the compiled auction on "
                 f"{EMD_THREADS} threads, {ours / 60:.1f} min ({ours / n_pairs * 1e3:.0f} ms/pair wall); certified "
                 f"relative error <= {bound:.2e} on every pair; measured vs exact on {len(pick)} pairs: max "
                 f"{max(errs):.1e}. Baseline EXTRAPOLATED: exact assignment {rate:.2f} s/pair (on those pairs, "
                 f"one core) x {n_pairs} pairs; the torch auction (the GPU path) on a CPU: {torch_rate:.2f} s/pair "
                 f"pooled. MMD-EMD={vals[0]:.4f}, COV={vals[1]:.2f}, 1-NNA={vals[2]:.2f}"),
    }


def bench_emd_subsample(n: int) -> dict:
    both, D, _, t_full = _emd_subgrid()
    n_pairs = len(both) * (len(both) - 1) // 2
    full_pairs = 2 * S_FULL * (2 * S_FULL - 1) // 2
    sub = M.subsample_points(both, n, seed=0)
    t0 = time.perf_counter()
    Dn, bound = E.pairwise_emd(sub, return_bound=True)
    sub_vals = _set_metrics(Dn, S_SUB)
    t_sub = time.perf_counter() - t0
    iu = np.triu_indices(len(both), k=1)
    rel = (Dn[iu] - D[iu]) / D[iu]
    # exact assignment is the faster solver below ~1000 points on a CPU: time it on a few pairs
    pick = np.linspace(0, n_pairs - 1, 4 if QUICK else 8).astype(int)
    t1 = time.perf_counter()
    for p in pick:
        E.emd_exact(sub[iu[0][p]], sub[iu[1][p]])
    exact_rate = (time.perf_counter() - t1) / len(pick)
    full_vals = _set_metrics(D, S_SUB)
    off = ~np.eye(len(both), dtype=bool)
    nn_full = np.where(off, D, np.inf).argmin(1)
    nn_sub = np.where(off, Dn, np.inf).argmin(1)
    baseline = t_full / n_pairs * full_pairs
    approx_s, exact_s = t_sub / n_pairs * full_pairs, exact_rate * full_pairs
    ours, solver = (approx_s, "approx") if approx_s <= exact_s else (exact_s, "exact")
    return {
        "name": f"EMD metric set at --emd-points {n} --emd {solver}, {S_FULL}x{S_FULL} shapes of {N_EMD} points",
        "baseline": "the same set at all points (approx)",
        "baseline_s": baseline, "ours_s": ours, "ratio": baseline / ours,
        "note": (f"BOTH EXTRAPOLATED from the same {S_SUB}x{S_SUB} shapes ({n_pairs} pairs) x {full_pairs} pairs: "
                 f"ours = the faster solver on a seeded {n}-point subsample per cloud: --emd approx "
                 f"{t_sub / n_pairs * 1e3:.0f} ms/pair ({approx_s / 60:.1f} min for the set), --emd exact "
                 f"{exact_rate * 1e3:.0f} ms/pair on {len(pick)} pairs ({exact_s / 60:.1f} min); baseline = row 2 "
                 f"(all {N_EMD} points, approx). Error (of the approx subsample EMD) vs all {N_EMD} points on those "
                 f"{n_pairs} pairs: EMD relative error mean {np.mean(rel):+.1%} (|.| mean {np.mean(np.abs(rel)):.1%}, "
                 f"max {np.max(np.abs(rel)):.1%}); MMD-EMD {sub_vals[0]:.4f} vs {full_vals[0]:.4f} "
                 f"({sub_vals[0] / full_vals[0] - 1:+.1%}), COV-EMD {sub_vals[1]:.2f} vs {full_vals[1]:.2f}, "
                 f"1-NNA-EMD {sub_vals[2]:.2f} vs {full_vals[2]:.2f}; nearest neighbour unchanged for "
                 f"{int((nn_full == nn_sub).sum())}/{len(both)} clouds; certified approximation bound <= {bound:.1e}"),
    }


def bench_emd_pair() -> dict:
    from trainer.emd_cpu import emd_auction_cpu

    N = 512 if QUICK else 2048
    P = 4 if QUICK else 8
    n_exact = 2 if QUICK else 3
    g = torch.Generator().manual_seed(5)
    a, b = torch.rand(P, N, 3, generator=g), torch.rand(P, N, 3, generator=g)
    an, bn = a.double().numpy(), b.double().numpy()
    emd_auction_cpu(an[0, :16], bn[0, :16])  # compile (or load numba's cache) outside the timing
    t0 = time.perf_counter()
    res = [emd_auction_cpu(an[p], bn[p]) for p in range(P)]
    ours = (time.perf_counter() - t0) / P
    t0 = time.perf_counter()
    torch_res = E.emd_approx(a, b)
    torch_rate = (time.perf_counter() - t0) / P
    t0 = time.perf_counter()
    exact = [E.emd_exact(an[p], bn[p]) for p in range(n_exact)]
    base = (time.perf_counter() - t0) / n_exact
    err = max((res[p].emd - e) / e for p, e in enumerate(exact))
    return {
        "name": f"EMD of one pair, {N} random points (uniform cube)",
        "baseline": "exact assignment (linear_sum_assignment)",
        "baseline_s": base, "ours_s": ours, "ratio": base / ours,
        "note": (f"baseline emd_exact (linear_sum_assignment) on {n_exact} pairs; ours the compiled auction, "
                 f"one pair at a time, one thread; rel. error vs exact max {err:.1e}, certified <= "
                 f"{max(r.rel_error_bound for r in res):.1e}; the torch auction (GPU path) on this CPU: "
                 f"{torch_rate:.2f} s/pair with {P} pairs pooled ({torch_rate / ours:.0f}x ours), certified <= "
                 f"{torch_res.rel_error_bound.max().item():.1e}"),
    }


def run() -> list[dict]:
    return [bench_cd_set(), bench_emd_set(), *(bench_emd_subsample(n) for n in SUBSAMPLES), bench_emd_pair()]


if __name__ == "__main__":
    rows = run()
    width = max(len(r["name"]) for r in rows)
    print(f"{'benchmark':<{width}}  {'baseline s':>10}  {'ours s':>9}  {'ratio':>7}")
    for r in rows:
        print(f"{r['name']:<{width}}  {r['baseline_s']:>10.4g}  {r['ours_s']:>9.4g}  {r['ratio']:>6.1f}x")
        print(f"    {r['note']}")
