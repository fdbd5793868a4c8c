"""Point-cloud generation metrics of the PointFlow protocol (Yang et al., 2019).

These are the numbers DPM3D (Luo & Hu, 2021) and the Deformable 3D Shape Diffusion paper
report: MMD, COV and 1-NNA under the Chamfer distance (CD) and the Earth Mover's distance
(EMD), and the JSD between occupancy distributions. Everything here is a pure function:
arrays in (numpy or torch, any float dtype), numbers out; no file I/O. The EMD itself lives in
:mod:`trainer.emd`, the tables in the papers' scales in :mod:`trainer.tables`.

Conventions (shared by every function below)
--------------------------------------------
* A *cloud* is an ``(N, 3)`` array; a *set* of clouds is ``(S, N, 3)``.
* ``CD(a, b) = mean_i min_j |a_i - b_j|^2 + mean_j min_i |a_i - b_j|^2`` -- squared Euclidean
  distances, each direction averaged over its points, the two averages summed (PointFlow's
  ``dl.mean(1) + dr.mean(1)``). Units: squared length.
* ``EMD(a, b) = min_sigma mean_i |a_i - b_sigma(i)|`` over permutations ``sigma`` of equal-size
  clouds -- Euclidean (not squared) ground distance, averaged over the points (PointFlow's
  ``match_cost / N``). Units: length. See :mod:`trainer.emd`.
* From a sample-by-reference distance matrix ``D_sr`` (S, R): MMD = mean over references of the
  distance to the closest sample; COV = fraction of references that are the nearest reference
  of at least one sample; 1-NNA = leave-one-out 1-nearest-neighbour accuracy over the union of
  both sets (0.5 is ideal, 0.0 means memorisation, 1.0 means separable sets).

Speed on a CPU
--------------
The CD matrix uses one ``scipy.spatial.cKDTree`` per cloud, built once and queried with the
points of every other cloud: exact nearest neighbours at about a millisecond per direction of
a 2048 x 2048 pair. EMD (:mod:`trainer.emd`) has an exact path
(``scipy.optimize.linear_sum_assignment``) and a certified epsilon-scaled auction that returns,
for every pair, a proven bound on its own error: compiled for the CPU
(:mod:`trainer.emd_cpu`, one pair per thread) and batched in torch for GPUs
(:func:`trainer.emd.emd_approx`).
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np
import torch
from scipy.spatial import cKDTree

from data_specs.spec import JSD_MODES, METRIC_NORMALIZATIONS

from ._clouds import Progress, _np_clouds, _Ticker
from .emd import EMD_APPROX_TOL, pairwise_emd

__all__ = [
    "NORMALIZATIONS",
    "JSD_MODES",
    "chamfer_distance",
    "pairwise_chamfer",
    "subsample_points",
    "normalize_clouds",
    "mmd",
    "coverage",
    "one_nn_accuracy",
    "jsd_between_point_cloud_sets",
    "compute_all_metrics",
]

NORMALIZATIONS = METRIC_NORMALIZATIONS


# ----------------------------------------------------------------------------- Chamfer


def chamfer_distance(a: Any, b: Any) -> float:
    """Chamfer distance between two clouds a (N, 3) and b (M, 3).

    Returns ``mean_i min_j |a_i - b_j|^2 + mean_j min_i |a_i - b_j|^2`` (squared length), with
    exact nearest neighbours from KD-trees.
    """
    a = _np_clouds(a, "a", ndim=2)
    b = _np_clouds(b, "b", ndim=2)
    d_ab, _ = cKDTree(b).query(a, k=1)
    d_ba, _ = cKDTree(a).query(b, k=1)
    return float(np.mean(d_ab**2) + np.mean(d_ba**2))


def _directional_sqdist(trees: Sequence[cKDTree], Q: np.ndarray, rows: Sequence[int],
                        tick: _Ticker, max_points: int, workers: int) -> np.ndarray:
    """out[t, q] = mean over the points of cloud Q[q] of the squared distance to cloud trees[t].

    trees: one KD-tree per target cloud; Q: (R, N, 3) query clouds; rows: which trees.
    Queries are stacked so one call covers many clouds (at most max_points points), on
    ``workers`` threads (cKDTree's convention: -1 = every core).
    """
    R, N, _ = Q.shape
    out = np.empty((len(rows), R))
    per_call = max(1, max_points // max(N, 1))
    flat = Q.reshape(-1, 3)
    for t_i, t in enumerate(rows):
        for s in range(0, R, per_call):
            e = min(R, s + per_call)
            d, _ = trees[t].query(flat[s * N:e * N], k=1, workers=workers)
            out[t_i, s:e] = (d.reshape(e - s, N) ** 2).mean(1)
        tick(R)
    return out


def pairwise_chamfer(A: Any, B: Any | None = None, progress: Progress = None,
                     max_points: int = 1 << 20, workers: int = -1) -> np.ndarray:
    """Chamfer distance between every cloud of A (S, N, 3) and every cloud of B (R, M, 3).

    Returns an (S, R) float64 matrix. One KD-tree is built per cloud and reused for all of its
    pairs: the trees of A are queried with B's points and those of B with A's points, so each
    ordered direction is computed once. With ``B=None`` the (S, S) matrix of A against itself
    is returned; it is symmetric by construction with a zero diagonal.
    Memory stays bounded: at most ``max_points`` query points are in flight at once.
    ``workers``: threads of the KD-tree queries (-1 = every core; the CLIs pass ``--threads``).
    ``progress``: None, a callable ``progress(advance, total)``, or a ``rich.progress.Progress``.
    """
    A = _np_clouds(A, "A")
    sym = B is None
    B = A if sym else _np_clouds(B, "B")
    S, R = len(A), len(B)
    trees_a = [cKDTree(x) for x in A]
    trees_b = trees_a if sym else [cKDTree(x) for x in B]
    tick = _Ticker(progress, (S * S) if sym else 2 * S * R, "Chamfer")
    # dir_ab[i, j]: B_j's points to cloud A_i; dir_ba[j, i]: A_i's points to cloud B_j.
    dir_ab = _directional_sqdist(trees_a, B, range(S), tick, max_points, workers)
    if sym:
        D = dir_ab + dir_ab.T
        np.fill_diagonal(D, 0.0)
        return D
    dir_ba = _directional_sqdist(trees_b, A, range(R), tick, max_points, workers)
    return dir_ab + dir_ba.T


# ----------------------------------------------------------------------------- subsampling


def subsample_points(X: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """A seeded random subset of ``n`` points of every cloud of X (S, N, 3), drawn without
    replacement and independently per cloud; X itself when n is 0 or at least N."""
    S, N, _ = X.shape
    if n <= 0 or n >= N:
        return X
    rng = np.random.default_rng(seed)
    idx = np.argsort(rng.random((S, N)), axis=1)[:, :n]
    return np.take_along_axis(X, idx[..., None], axis=1)


# ----------------------------------------------------------------------------- normalisation


def normalize_clouds(X: Any, mode: str = "shape_bbox", reference: Any | None = None) -> np.ndarray:
    """Normalise a set of clouds X (S, N, 3) before evaluation; returns float64 (S, N, 3).

    shape_bbox (default; DPM3D / ShapeGF): per shape, translate the bounding-box centre to the
        origin and divide by half its longest side, so every shape spans [-1, 1] on its longest
        axis and lies inside the cube [-1, 1]^3.
    shape_unit (DPM3D's ``test_gen.py`` option of this name): per shape, translate the mean
        (centroid) to the origin and divide by the standard deviation of all 3N coordinates of
        the cloud taken together (with Bessel's correction, as ``torch.Tensor.std``), so the
        coordinates have unit spread.
    shape_sphere: per shape, translate the centroid to the origin and divide by the largest
        point norm, so every shape lies in the unit ball and touches its surface (the
        unit-sphere convention of PointNet-era code).
    global: one translation (the mean of all points) and one scale (the largest point norm
        after that translation) for the whole collection. To apply the same transform to two
        sets, pass the other one as ``reference``: the statistics are taken over X and
        reference together (so calling it for samples with reference=refs and for refs with
        reference=samples transforms both identically).
    none: a copy of X.
    A zero scale (a single repeated point; for shape_unit, all 3N coordinates equal) leaves the
    shape only translated.
    """
    if mode not in NORMALIZATIONS:
        raise ValueError(f"unknown normalization {mode!r}; allowed: {', '.join(NORMALIZATIONS)}")
    X = _np_clouds(X, "X")
    if mode == "none":
        return X.copy()
    if mode == "shape_bbox":
        lo, hi = X.min(1, keepdims=True), X.max(1, keepdims=True)
        centre = (lo + hi) / 2
        scale = ((hi - lo).max(-1, keepdims=True)) / 2
    elif mode == "shape_unit":
        centre = X.mean(1, keepdims=True)
        # of the raw coordinates, before centring: DPM3D's definition
        scale = X.reshape(len(X), -1).std(1, ddof=1)[:, None, None]
    elif mode == "shape_sphere":
        centre = X.mean(1, keepdims=True)
        scale = np.linalg.norm(X - centre, axis=-1).max(-1)[:, None, None]
    else:  # global
        pool = X if reference is None else np.concatenate(
            [X.reshape(-1, 3), _np_clouds(reference, "reference").reshape(-1, 3)])
        pool = pool.reshape(-1, 3)
        centre = pool.mean(0)
        scale = np.linalg.norm(pool - centre, axis=-1).max()
    scale = np.where(scale > 0, scale, 1.0)
    return (X - centre) / scale


# ----------------------------------------------------------------------------- set metrics


def mmd(D_sr: Any) -> float:
    """Minimum matching distance: mean over references (columns of D_sr (S, R)) of the
    distance to the closest sample."""
    D = np.asarray(D_sr, dtype=np.float64)
    return float(D.min(0).mean())


def coverage(D_sr: Any) -> float:
    """Coverage: fraction of references (columns of D_sr (S, R)) that are the nearest reference
    of at least one sample (ties go to the lowest reference index)."""
    D = np.asarray(D_sr, dtype=np.float64)
    return float(np.unique(D.argmin(1)).size / D.shape[1])


def one_nn_accuracy(D_ss: Any, D_rr: Any, D_sr: Any) -> float:
    """Leave-one-out 1-NN classifier accuracy over samples and references together.

    D_ss (S, S), D_rr (R, R), D_sr (S, R) distance matrices. Each cloud is classified by its
    nearest neighbour among all other S + R - 1 clouds; a sample is correct if that neighbour
    is a sample, a reference if it is a reference. Returns the fraction correct (0.5 ideal).
    Ties go to the lowest index in the order [samples, references].
    """
    D_ss, D_rr, D_sr = (np.asarray(x, dtype=np.float64) for x in (D_ss, D_rr, D_sr))
    S, R = D_sr.shape
    full = np.block([[D_ss, D_sr], [D_sr.T, D_rr]])
    np.fill_diagonal(full, np.inf)
    label = np.r_[np.ones(S, bool), np.zeros(R, bool)]
    return float((label[full.argmin(1)] == label).mean())


# ----------------------------------------------------------------------------- JSD


def _occupancy(X: np.ndarray, resolution: int, bound: float, sphere: bool, count: str, workers: int = -1) -> np.ndarray:
    """Histogram of X (S, N, 3) over the lattice points of resolution^3 spanning
    [-bound, bound]^3 (optionally only those within radius bound): every point goes to its
    nearest lattice point."""
    axis = np.linspace(-bound, bound, resolution)
    if not sphere:
        # Nearest point of a regular lattice = per-axis rounding (clipped to the lattice).
        idx = np.clip(np.rint((X + bound) / (2 * bound) * (resolution - 1)), 0, resolution - 1)
        cell = (idx[..., 0] * resolution + idx[..., 1]) * resolution + idx[..., 2]
        n_cells = resolution**3
    else:
        grid = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
        grid = grid[np.linalg.norm(grid, axis=1) <= bound]
        _, cell = cKDTree(grid).query(X.reshape(-1, 3), k=1, workers=workers)
        cell = cell.reshape(X.shape[:2])
        n_cells = len(grid)
    cell = cell.astype(np.int64)
    if count == "points":
        return np.bincount(cell.ravel(), minlength=n_cells).astype(np.float64)
    # "clouds": each cloud counts once per occupied cell.
    shape_id = np.repeat(np.arange(X.shape[0]), X.shape[1])
    occupied = np.unique(shape_id * n_cells + cell.ravel()) % n_cells
    return np.bincount(occupied, minlength=n_cells).astype(np.float64)


def _jsd(p: np.ndarray, q: np.ndarray, base: float) -> float:
    p, q = p / p.sum(), q / q.sum()
    m = (p + q) / 2

    def kl(x: np.ndarray) -> float:
        nz = x > 0
        return float(np.sum(x[nz] * np.log(x[nz] / m[nz])))

    return max(0.0, 0.5 * (kl(p) + kl(q))) / math.log(base)


def jsd_between_point_cloud_sets(samples: Any, refs: Any, resolution: int = 28,
                                 bound: float | None = None, mode: str = "dpm3d",
                                 count: str = "points", base: float = 2.0, workers: int = -1) -> float:
    """Jensen-Shannon divergence between the occupancy distributions of two sets of clouds.

    samples (S, N, 3), refs (R, M, 3). For each set, a lattice of resolution^3 points spanning
    [-bound, bound]^3 (spacing 2 * bound / (resolution - 1)) receives every point of every cloud
    at its nearest lattice point; the two histograms, normalised to distributions P and Q, give
    ``JSD = (KL(P||M) + KL(Q||M)) / 2`` with ``M = (P + Q) / 2``.

    This is the definition of PointFlow's ``jsd_between_point_cloud_sets`` (from Achlioptas et
    al.'s latent_3d_points), which DPM3D reuses unchanged: the histogram it feeds to the JSD is
    ``grid_counters``, a count of *points* per lattice point (its per-cloud occupancy
    ``grid_bernoulli_rvars`` only enters an entropy it discards), and its entropies are taken
    with ``base=2``. Hence the defaults ``count="points"`` and ``base=2.0``;
    ``count="clouds"`` counts each cloud at most once per lattice point and ``base=math.e``
    gives nats.

    mode="dpm3d" (default): exactly PointFlow/DPM3D's grid, the JSD of their published tables:
        bound = 0.5 and only the lattice points inside the ball of radius 0.5
        (``in_unit_sphere=True``). DPM3D evaluates on clouds normalised to [-1, 1]
        (shape_bbox), so most points lie outside that ball; their code does not drop them but
        assigns each to its nearest lattice point (sklearn NearestNeighbors), i.e. they pile up
        on the boundary shell of the ball. This mode does the same, so our figure is theirs.
    mode="cube": bound = 1.0 and the full cube -- the [-1, 1]^3 box that
        ``normalize_clouds(..., "shape_bbox")`` puts every shape in, so no point falls outside
        and every lattice point can be told apart; points outside the cube (other
        normalisations) are clipped onto its faces. On shape_bbox clouds it is 1.3-7x larger
        than the dpm3d figure: never compare it with published JSD.
    bound overrides the half-width of the lattice of either mode; workers: threads of the
    nearest-lattice-point queries (-1 = every core).
    """
    if mode not in JSD_MODES:
        raise ValueError(f"unknown jsd mode {mode!r}; allowed: {', '.join(JSD_MODES)}")
    if count not in ("points", "clouds"):
        raise ValueError(f"unknown count {count!r}; allowed: points, clouds")
    X, Y = _np_clouds(samples, "samples"), _np_clouds(refs, "refs")
    sphere = mode == "dpm3d"
    if bound is None:
        bound = 0.5 if sphere else 1.0
    p = _occupancy(X, resolution, float(bound), sphere, count, workers)
    q = _occupancy(Y, resolution, float(bound), sphere, count, workers)
    return _jsd(p, q, base)


# ----------------------------------------------------------------------------- all metrics


def compute_all_metrics(samples: Any, refs: Any, normalization: str = "shape_bbox",
                        emd: str = "approx", jsd_mode: str = "dpm3d", progress: Progress = None,
                        jsd_resolution: int = 28, emd_tol: float = EMD_APPROX_TOL,
                        emd_device: str | torch.device | None = None, emd_points: int = 0,
                        emd_seed: int = 0, workers: int = -1) -> dict:
    """All PointFlow-protocol metrics of generated ``samples`` (S, N, 3) against ``refs`` (R, N, 3).

    normalization: see :func:`normalize_clouds` (``global`` uses both sets jointly).
    emd: "approx" (certified auction, relative error <= emd_tol: compiled on the CPU,
        :func:`trainer.emd_cpu.emd_auction_cpu`, about 60 ms per 2048-point pair and core; the
        batched torch :func:`trainer.emd.emd_approx` on ``emd_device="cuda"``), "exact"
        (assignment per pair: 1.6-5.7 s per 2048-point pair on a CPU) or "none" (EMD metrics
        NaN). The EMD matrix has (S + R)(S + R - 1) / 2 pairs: 19,900 for 100 x 100 shapes.
    emd_points: compute EMD on a seeded random subsample of this many points per cloud (drawn
        independently for every cloud, after normalisation, with ``emd_seed``); 0 or at least N
        means all points. CD and JSD always use all points. ``bench/bench_metrics.py`` measures
        the error this costs against all 2048 points and the time it saves.
    jsd_mode: see :func:`jsd_between_point_cloud_sets` (default: the published grid).
    workers: threads of the KD-tree queries of the Chamfer matrix and the JSD, and of the CPU
        EMD auction (-1 = every core).
    Returns raw values: ``MMD-CD`` (squared length), ``COV-CD``, ``1-NNA-CD`` (fractions),
    ``MMD-EMD`` (length), ``COV-EMD``, ``1-NNA-EMD``, ``JSD`` (bits), plus ``protocol``, a dict
    recording how they were computed. :func:`trainer.tables.format_table` prints them in the papers' scales.
    """
    if emd not in ("approx", "exact", "none"):
        raise ValueError(f"unknown emd {emd!r}; allowed: approx, exact, none")
    if jsd_mode not in JSD_MODES:
        raise ValueError(f"unknown jsd mode {jsd_mode!r}; allowed: {', '.join(JSD_MODES)}")
    if emd_points < 0:
        raise ValueError(f"emd_points must be >= 0 (0 = all points), got {emd_points}")
    X = _np_clouds(samples, "samples")
    Y = _np_clouds(refs, "refs")
    if X.shape[1:] != Y.shape[1:]:
        raise ValueError(f"samples and refs need the same points per cloud, got {X.shape} and {Y.shape}")
    S, R = len(X), len(Y)
    Xn = normalize_clouds(X, normalization, reference=Y)
    Yn = normalize_clouds(Y, normalization, reference=X)
    both = np.concatenate([Xn, Yn])

    def split(D: np.ndarray):
        return D[:S, :S], D[S:, S:], D[:S, S:]

    out: dict[str, Any] = {}
    ss, rr, sr = split(pairwise_chamfer(both, progress=progress, workers=workers))
    out["MMD-CD"], out["COV-CD"], out["1-NNA-CD"] = mmd(sr), coverage(sr), one_nn_accuracy(ss, rr, sr)
    bound = 0.0
    if emd == "none":
        out["MMD-EMD"] = out["COV-EMD"] = out["1-NNA-EMD"] = float("nan")
    else:
        D, bound = pairwise_emd(subsample_points(both, emd_points, emd_seed), exact=emd == "exact", tol=emd_tol,
                                progress=progress, device=emd_device, return_bound=True, threads=workers)
        ss, rr, sr = split(D)
        out["MMD-EMD"], out["COV-EMD"], out["1-NNA-EMD"] = mmd(sr), coverage(sr), one_nn_accuracy(ss, rr, sr)
    out["JSD"] = jsd_between_point_cloud_sets(Xn, Yn, resolution=jsd_resolution, mode=jsd_mode, workers=workers)
    out["protocol"] = {
        "name": "PointFlow",
        "normalization": normalization,
        "n_samples": S,
        "n_references": R,
        "n_points": int(X.shape[1]),
        "cd": "squared Euclidean, mean per direction, summed; exact KD-tree neighbours",
        "emd": emd,
        "emd_exact": emd == "exact",
        "emd_declared_rel_error_bound": 0.0 if emd == "exact" else (emd_tol if emd == "approx" else None),
        "emd_certified_rel_error_max": bound if emd != "none" else None,
        "emd_points": int(min(emd_points, X.shape[1]) if emd_points > 0 else X.shape[1]),
        "emd_subsample_seed": emd_seed if 0 < emd_points < X.shape[1] else None,
        "jsd_mode": jsd_mode,
        "jsd_resolution": jsd_resolution,
        "jsd_count": "points",
        "jsd_log_base": 2,
    }
    return out
