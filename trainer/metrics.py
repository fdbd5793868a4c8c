"""Point-cloud generation metrics of the PointFlow protocol (Yang et al., 2019).

These are the numbers DPM3D (Luo & Hu, 2021) and the Deformable 3D Shape Diffusion paper
report: MMD, COV and 1-NNA under the Chamfer distance (CD) and the Earth Mover's distance
(EMD), and the JSD between occupancy distributions. Everything here is a pure function:
arrays in (numpy or torch, any float dtype), numbers out; no file I/O.

Conventions (shared by every function below)
--------------------------------------------
* A *cloud* is an ``(N, 3)`` array; a *set* of clouds is ``(S, N, 3)``.
* ``CD(a, b) = mean_i min_j |a_i - b_j|^2 + mean_j min_i |a_i - b_j|^2`` -- squared Euclidean
  distances, each direction averaged over its points, the two averages summed (PointFlow's
  ``dl.mean(1) + dr.mean(1)``). Units: squared length.
* ``EMD(a, b) = min_sigma mean_i |a_i - b_sigma(i)|`` over permutations ``sigma`` of equal-size
  clouds -- Euclidean (not squared) ground distance, averaged over the points (PointFlow's
  ``match_cost / N``). Units: length.
* From a sample-by-reference distance matrix ``D_sr`` (S, R): MMD = mean over references of the
  distance to the closest sample; COV = fraction of references that are the nearest reference
  of at least one sample; 1-NNA = leave-one-out 1-nearest-neighbour accuracy over the union of
  both sets (0.5 is ideal, 0.0 means memorisation, 1.0 means separable sets).

Speed on a CPU
--------------
The CD matrix uses one ``scipy.spatial.cKDTree`` per cloud, built once and queried with the
points of every other cloud: exact nearest neighbours at about a millisecond per direction of
a 2048 x 2048 pair. EMD has an exact path (``scipy.optimize.linear_sum_assignment``) and a
batched torch approximation (:func:`emd_approx`, an epsilon-scaled auction) that returns, for
every pair, a certified bound on its own error.
"""
from __future__ import annotations

import math
from typing import Any, Callable, NamedTuple, Sequence

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist as _scipy_cdist

__all__ = [
    "NORMALIZATIONS",
    "JSD_MODES",
    "EMDApprox",
    "chamfer_distance",
    "pairwise_chamfer",
    "emd_exact",
    "emd_approx",
    "pairwise_emd",
    "subsample_points",
    "normalize_clouds",
    "mmd",
    "coverage",
    "one_nn_accuracy",
    "jsd_between_point_cloud_sets",
    "compute_all_metrics",
    "format_table",
    "PAPER_SCALES",
    "paper_scale_cell",
]

NORMALIZATIONS = ("shape_bbox", "shape_unit", "global", "none")
JSD_MODES = ("self", "dpm3d")

# Default certified relative-error tolerance of emd_approx: every returned value is proven to
# be within this fraction above the exact EMD (measured errors are 10-100x smaller).
EMD_APPROX_TOL = 1e-2

Progress = Any  # None, a callable(advance: int, total: int), or a rich.progress.Progress


# ----------------------------------------------------------------------------- helpers


def _np_clouds(X: Any, name: str = "clouds", ndim: int = 3) -> np.ndarray:
    """Any array-like -> float64 numpy array of shape (..., 3), checked."""
    if isinstance(X, torch.Tensor):
        X = X.detach().cpu().numpy()
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != ndim or X.shape[-1] != 3:
        want = "(N, 3)" if ndim == 2 else "(S, N, 3)"
        raise ValueError(f"{name} must have shape {want}, got {X.shape}")
    return X


class _Ticker:
    """Uniform progress reporting: None, a callable(advance, total) or a rich Progress."""

    def __init__(self, progress: Progress, total: int, description: str):
        self.total = total
        self._call: Callable[[int], None] | None = None
        if progress is None:
            return
        if hasattr(progress, "add_task") and hasattr(progress, "advance"):
            task = progress.add_task(description, total=total)
            self._call = lambda n: progress.advance(task, n)
        elif callable(progress):
            self._call = lambda n: progress(n, total)
        else:
            raise TypeError("progress must be None, a callable(advance, total) or a rich Progress")

    def __call__(self, n: int) -> None:
        if self._call is not None and n:
            self._call(n)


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
                        tick: _Ticker, max_points: int) -> np.ndarray:
    """out[t, q] = mean over the points of cloud Q[q] of the squared distance to cloud trees[t].

    trees: one KD-tree per target cloud; Q: (R, N, 3) query clouds; rows: which trees.
    Queries are stacked so one call covers many clouds (at most max_points points).
    """
    R, N, _ = Q.shape
    out = np.empty((len(rows), R))
    per_call = max(1, max_points // max(N, 1))
    flat = Q.reshape(-1, 3)
    for t_i, t in enumerate(rows):
        for s in range(0, R, per_call):
            e = min(R, s + per_call)
            d, _ = trees[t].query(flat[s * N:e * N], k=1, workers=-1)
            out[t_i, s:e] = (d.reshape(e - s, N) ** 2).mean(1)
        tick(R)
    return out


def pairwise_chamfer(A: Any, B: Any | None = None, progress: Progress = None,
                     max_points: int = 1 << 20) -> np.ndarray:
    """Chamfer distance between every cloud of A (S, N, 3) and every cloud of B (R, M, 3).

    Returns an (S, R) float64 matrix. One KD-tree is built per cloud and reused for all of its
    pairs: the trees of A are queried with B's points and those of B with A's points, so each
    ordered direction is computed once. With ``B=None`` the (S, S) matrix of A against itself
    is returned; it is symmetric by construction with a zero diagonal.
    Memory stays bounded: at most ``max_points`` query points are in flight at once.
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
    dir_ab = _directional_sqdist(trees_a, B, range(S), tick, max_points)
    if sym:
        D = dir_ab + dir_ab.T
        np.fill_diagonal(D, 0.0)
        return D
    dir_ba = _directional_sqdist(trees_b, A, range(R), tick, max_points)
    return dir_ab + dir_ba.T


# ----------------------------------------------------------------------------- EMD


def emd_exact(a: Any, b: Any) -> float:
    """Exact EMD between equal-size clouds a (N, 3) and b (N, 3).

    Optimal assignment (``scipy.optimize.linear_sum_assignment``) on the (N, N) matrix of
    Euclidean distances; returns the mean matched distance (length units).
    """
    a = _np_clouds(a, "a", ndim=2)
    b = _np_clouds(b, "b", ndim=2)
    if a.shape != b.shape:
        raise ValueError(f"EMD needs equal-size clouds, got {a.shape} and {b.shape}")
    C = _scipy_cdist(a, b)
    r, c = linear_sum_assignment(C)
    return float(C[r, c].mean())


class EMDApprox(NamedTuple):
    """Result of :func:`emd_approx` for P pairs (all tensors on the input's device).

    emd:         (P,) float64, mean matched distance of the returned permutation: an upper bound
                 on the exact EMD.
    lower_bound: (P,) float64, a certified lower bound on the exact EMD (auction duals and the
                 epsilon-complementary-slackness bound), so
                 ``(emd - lower_bound) / lower_bound`` bounds the relative error.
    exact:       (P,) bool, True where the certificate proves ``emd`` optimal up to float32
                 round-off (1e-6 relative).
    """

    emd: torch.Tensor
    lower_bound: torch.Tensor
    exact: torch.Tensor

    @property
    def rel_error_bound(self) -> torch.Tensor:
        """(P,) certified bound on ``(emd - exact) / exact`` (0 where both are 0)."""
        gap = self.emd - self.lower_bound
        return torch.where(gap > 0, gap / self.lower_bound.clamp_min(1e-300), torch.zeros_like(gap))


class _Auction:
    """Batched epsilon-scaling auction for min-cost assignment between point clouds.

    A pool of ``Q`` slots each holds one pair (its (N, M) cost matrix in float32, M = N padded
    to whole blocks with +inf costs). All slots bid together, Jacobi style: every unassigned
    person (a point of ``a``) bids for the object (a point of ``b``) of least reduced cost
    ``C_ij + p_j``, raising its price by the margin to the second best plus ``eps``. A slot whose
    persons are all assigned ends its phase on its own: its certificate is checked, and it
    either finishes (and the next pair is loaded into the slot, so the pool stays busy) or
    divides ``eps`` by ``eps_decay`` and lets the persons violating eps-complementary
    slackness bid again.

    Certificate. With prices p, ``u_i <= min_j (C_ij + p_j)`` and ``v_j = -p_j`` are dual
    feasible, so ``mean(u) - mean(p)`` is a lower bound on the EMD; every person satisfies
    eps-CS, so ``primal <= EMD + eps``. A slot finishes once the smaller of the two gaps is at
    most ``tol`` times the lower bound. Since eps stops at ``tol * lb`` (lb: the nearest-
    neighbour lower bound) the bound is always reached when lb > 0.

    Bids scan a per-person list of its ``k`` cheapest objects (by reduced cost) plus a bound
    ``T`` on everything else; prices only rise, so a list stays exact until its second best
    exceeds ``T``, and only then is the row rescanned (via exact per-block minima of the
    reduced row, with objects in a spatial order so that blocks are compact).
    """

    BLOCK = 16   # objects per block in a rescan
    BLOCKS = 8   # blocks kept per rescan (so k <= BLOCK * BLOCKS - 1 candidates are exact)
    CHECK_EVERY = 4  # rounds between looks for slots whose phase has ended

    def __init__(self, a: torch.Tensor, b: torch.Tensor, tol: float, k: int, eps_decay: float,
                 max_phases: int, memory_mb: float):
        self.a, self.b = a, b
        P, N, _ = a.shape
        self.P, self.N = P, N
        self.dev = a.device
        self.tol, self.decay, self.max_phases = float(tol), float(eps_decay), int(max_phases)
        bs = self.BLOCK
        self.nb = -(-N // bs)
        self.M = self.nb * bs
        self.kb = min(self.BLOCKS, self.nb)
        self.k = max(2, min(k, self.kb * bs - 1, self.M))
        bytes_per_slot = 4 * N * self.M + N * self.k * 12 + 64 * N
        self.Q = int(max(1, min(P, 256, memory_mb * 2**20 // bytes_per_slot)))
        Q, M, dev, f32 = self.Q, self.M, self.dev, torch.float32
        self.C = torch.empty(Q, N, M, dtype=f32, device=dev)
        self.Cf = self.C.view(Q * N, M)
        # Arrays over persons / objects carry one extra "sink" entry at the end: the losers of
        # a bidding round write there, which keeps every update a single unmasked scatter.
        self.sink_row, self.sink_obj = Q * N, Q * M
        self.price = torch.zeros(Q * M + 1, dtype=f32, device=dev)
        self.pv = self.price[: Q * M].view(Q, M)
        self.owner = torch.full((Q * M + 1,), -1, dtype=torch.long, device=dev)
        self.best = torch.empty(Q * M + 1, dtype=f32, device=dev)
        self.winner = torch.empty(Q * M + 1, dtype=torch.long, device=dev)
        self.asg = torch.zeros(Q * N + 1, dtype=torch.long, device=dev)
        self.cand = torch.zeros(Q * N, self.k, dtype=torch.long, device=dev)
        self.ccost = torch.zeros(Q * N, self.k, dtype=f32, device=dev)
        self.T = torch.zeros(Q * N, dtype=f32, device=dev)
        self.slot_pair = torch.full((Q,), -1, dtype=torch.long, device=dev)
        self.eps = torch.zeros(Q, dtype=torch.float64, device=dev)
        self.eps_row = torch.zeros(Q * N, dtype=f32, device=dev)
        self.eps_min = torch.zeros(Q, dtype=torch.float64, device=dev)
        self.lb = torch.zeros(Q, dtype=torch.float64, device=dev)
        self.phase = torch.zeros(Q, dtype=torch.long, device=dev)
        self.offs = torch.arange(bs, device=dev)
        self.arangeN = torch.arange(N, device=dev)
        self.out_emd = torch.zeros(P, dtype=torch.float64, device=dev)
        self.out_lb = torch.zeros(P, dtype=torch.float64, device=dev)
        self.out_exact = torch.zeros(P, dtype=torch.bool, device=dev)
        self.stats = {"iterations": 0, "bids": 0, "rescans": 0, "phases": 0}

    # -- slot management ---------------------------------------------------------------

    def _load(self, slots: list[int], pairs: list[int]) -> torch.Tensor:
        """Put pairs into free slots; returns the rows (persons) that start bidding."""
        N, M = self.N, self.M
        new_rows = []
        for s, p in zip(slots, pairs):
            a, b = self.a[p].float(), self.b[p].float()
            b = b[_spatial_order(b)]
            C = self.C[s]
            # 'donot_use_mm': the matmul expansion loses the small distances that matter here.
            C[:, :N] = torch.cdist(a, b, compute_mode="donot_use_mm_for_euclid_dist")
            C[:, N:] = float("inf")
            lb = max(C.amin(1).double().mean().item(), C[:, :N].amin(0).double().mean().item())
            if lb > 0:
                scale = lb
            else:  # every point has an exact twin: fall back to an absolute scale
                finite_mean = C[:, :N].double().mean().item()
                scale = 1e-3 * finite_mean if finite_mean > 0 else 1.0
            self.lb[s] = lb
            self.eps[s] = scale
            self.eps_row[s * N:(s + 1) * N] = scale
            self.eps_min[s] = self.tol * scale
            self.phase[s] = 0
            self.slot_pair[s] = p
            self.pv[s].zero_()
            self.owner[s * M:(s + 1) * M] = -1
            rows = torch.arange(s * N, (s + 1) * N, device=self.dev)
            self._rescan(rows)
            new_rows.append(rows)
        return torch.cat(new_rows) if new_rows else torch.empty(0, dtype=torch.long, device=self.dev)

    def _rescan(self, rows: torch.Tensor) -> None:
        """Rebuild the candidate lists and bounds T of the given rows from their full rows."""
        self.stats["rescans"] += rows.numel()
        chunk = max(1, (1 << 22) // self.M)  # bounds the (rows, M) temporaries to 16 MiB
        for c in range(0, rows.numel(), chunk):
            self._rescan_chunk(rows[c:c + chunk])

    def _rescan_chunk(self, rows: torch.Tensor) -> None:
        N, M, bs, nb, kb, k = self.N, self.M, self.BLOCK, self.nb, self.kb, self.k
        K = rows.numel()
        slot = rows // N
        Crow = self.Cf.index_select(0, rows)
        R = Crow + self.pv.index_select(0, slot)  # (K, M) reduced costs
        if kb < nb:
            # The m smallest entries of a row lie in its m blocks of smallest minimum, so the
            # kb selected blocks hold the exact top entries and the (kb+1)-th block minimum
            # bounds every entry outside them.
            vb, ib = R.view(K, nb, bs).amin(2).topk(kb + 1, dim=1, largest=False)
            cols = (ib[:, :kb, None] * bs + self.offs).reshape(K, kb * bs)
            Rs = torch.gather(R, 1, cols)
            outside = vb[:, kb]
        else:
            cols = torch.arange(M, device=self.dev).expand(K, M)
            Rs = R
            outside = None
        kk = min(k + 1, Rs.shape[1])
        v, pos = Rs.topk(kk, dim=1, largest=False)
        local = torch.gather(cols, 1, pos[:, :k])
        self.cand[rows] = local + (slot * M)[:, None]
        self.ccost[rows] = torch.gather(Crow, 1, local)
        t = v[:, k] if kk > k else torch.full((K,), float("inf"), device=self.dev)
        self.T[rows] = t if outside is None else torch.minimum(t, outside)

    # -- bidding ------------------------------------------------------------------------

    def _top2(self, rows: torch.Tensor):
        ci = self.cand.index_select(0, rows)
        cc = self.ccost.index_select(0, rows)
        w, pos = (cc + self.price.take(ci)).topk(2, dim=1, largest=False)
        return ci, cc, w, pos

    def _bid_round(self, rows: torch.Tensor) -> torch.Tensor:
        """One Jacobi round: all `rows` bid; returns the rows left unassigned afterwards."""
        self.stats["iterations"] += 1
        self.stats["bids"] += rows.numel()
        ci, cc, w, pos = self._top2(rows)
        stale = w[:, 1] > self.T.index_select(0, rows)
        if bool(stale.any()):
            self._rescan(rows[stale])
            ci, cc, w, pos = self._top2(rows)
        p0 = pos[:, :1]
        j1 = torch.gather(ci, 1, p0).squeeze(1)
        bid = w[:, 1] - torch.gather(cc, 1, p0).squeeze(1) + self.eps_row.index_select(0, rows)
        best, winner = self.best, self.winner
        best.scatter_reduce_(0, j1, bid, "amax", include_self=False)
        top = bid == best.index_select(0, j1)
        # Ties (equal bids) go to the highest row id: deterministic, one winner per object.
        winner.scatter_reduce_(0, j1, torch.where(top, rows, -1), "amax", include_self=False)
        won = winner.index_select(0, j1) == rows
        prev = self.owner.index_select(0, j1)
        to = torch.where(won, j1, self.sink_obj)
        self.owner[to] = rows
        self.price[to] = bid
        self.asg[torch.where(won, rows, self.sink_row)] = j1
        left = torch.where(won, prev, rows)  # losers bid again, displaced owners join them
        return left[left >= 0]

    # -- phases -------------------------------------------------------------------------

    def _end_phase(self, slots: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Certify the slots whose persons are all assigned. Returns (finished slots, rows
        that must bid again for the others)."""
        N, M = self.N, self.M
        self.stats["phases"] += slots.numel()
        rows = (slots[:, None] * N + self.arangeN).reshape(-1)
        u = torch.minimum((self.ccost[rows] + self.price.take(self.cand[rows])).amin(1), self.T[rows])
        asg = self.asg[rows]
        acost = self.Cf.view(-1).take(rows * M + asg - (rows // N) * M)
        primal = acost.view(-1, N).double().mean(1)
        obj = (slots[:, None] * M + self.arangeN).reshape(-1)
        dual = u.view(-1, N).double().mean(1) - self.price[obj].view(-1, N).double().mean(1)
        lower = torch.maximum(dual, self.lb[slots])
        gap = torch.minimum(primal - lower, self.eps[slots]).clamp_min(0.0)
        done = ((gap <= self.tol * lower) | (primal <= 0)
                | (self.phase[slots] + 1 >= self.max_phases))
        fin = slots[done]
        if fin.numel():
            pairs = self.slot_pair[fin]
            self.out_emd[pairs] = primal[done]
            self.out_lb[pairs] = (primal - gap)[done]
            self.out_exact[pairs] = gap[done] <= 1e-6 * primal[done]
            self.slot_pair[fin] = -1
        cont = slots[~done]
        if not cont.numel():
            return fin, rows[:0]
        self.eps[cont] = torch.maximum(self.eps[cont] / self.decay, self.eps_min[cont])
        self.phase[cont] += 1
        crow = (cont[:, None] * N + self.arangeN).reshape(-1)
        self.eps_row[crow] = self.eps[cont].float().repeat_interleave(N)
        keep = ~done.repeat_interleave(N)
        slack = acost[keep] + self.price.take(asg[keep]) - u[keep]
        viol = crow[slack > self.eps_row.index_select(0, crow)]
        self.owner[self.asg[viol]] = -1
        return fin, viol

    def run(self) -> EMDApprox:
        N, Q = self.N, self.Q
        pending = list(range(self.P))
        rows = self._load(list(range(min(Q, len(pending)))), pending[:Q])
        pending = pending[Q:]
        occupied = int(min(Q, self.P))
        rounds = 0
        while occupied:
            if rows.numel():
                rows = self._bid_round(rows)
                rounds += 1
                # A phase lasts hundreds of rounds: looking for finished slots every few rounds
                # saves per-round work and idles a finished slot for at most that long.
                if rounds % self.CHECK_EVERY and rows.numel():
                    continue
            busy = torch.bincount(rows // N, minlength=Q) if rows.numel() else torch.zeros(
                Q, dtype=torch.long, device=self.dev)
            ended = ((self.slot_pair >= 0) & (busy == 0)).nonzero().squeeze(1)
            if ended.numel():
                fin, again = self._end_phase(ended)
                parts = [rows, again]
                occupied -= fin.numel()
                if fin.numel() and pending:
                    take = min(fin.numel(), len(pending))
                    parts.append(self._load(fin[:take].tolist(), pending[:take]))
                    pending = pending[take:]
                    occupied += take
                rows = torch.cat(parts)
        return EMDApprox(self.out_emd, self.out_lb, self.out_exact)


def _spatial_order(x: torch.Tensor) -> torch.Tensor:
    """Permutation of the points x (N, 3) along a Morton (Z-order) curve of their bounding box,
    so that consecutive points are close in space."""
    lo, hi = x.amin(0), x.amax(0)
    q = ((x - lo) / (hi - lo).clamp_min(1e-12) * 1023).long().clamp_(0, 1023)

    def spread(v: torch.Tensor) -> torch.Tensor:  # 10 bits -> every third bit
        v = (v | (v << 16)) & 0x030000FF
        v = (v | (v << 8)) & 0x0300F00F
        v = (v | (v << 4)) & 0x030C30C3
        return (v | (v << 2)) & 0x09249249

    code = spread(q[:, 0]) | (spread(q[:, 1]) << 1) | (spread(q[:, 2]) << 2)
    return code.argsort()


def emd_approx(a: Any, b: Any, tol: float = EMD_APPROX_TOL, *, candidates: int = 32,
               eps_decay: float = 8.0, max_phases: int = 12, memory_mb: float = 512.0,
               cpu_threads: int | None = 1, return_stats: bool = False):
    """Certified approximate EMD for P pairs of equal-size clouds, batched in torch.

    a, b: (P, N, 3) tensors (or arrays) on any device; pair p is (a[p], b[p]).
    tol: target certified relative error; each pair stops once its value is proven to be at
         most ``(1 + tol)`` times its exact EMD (measured errors are typically 1e-5..1e-3 at
         the default 1e-2, see tests/test_metrics.py and bench/bench_metrics.py).
    candidates: per-point candidate list length of the auction.
    eps_decay: epsilon-scaling factor between auction phases.
    max_phases: cap on phases per pair (only reached when the certificate cannot be met, e.g.
         clouds whose points all have exact twins; the returned bound stays honest).
    memory_mb: budget for the pool of pairs solved together (each slot holds its float32
         (N, N) cost matrix, 16 MiB at N = 2048, so 512 MiB pools 30 such pairs).
    cpu_threads: torch intra-op threads while solving on a CPU (restored afterwards; None
         leaves the setting alone). The auction issues many small ops, for which OpenMP
         fork/join costs more than it saves: one thread is faster, and on a busy machine
         several threads were measured 10x slower.
    Returns :class:`EMDApprox` (emd, lower_bound, exact), each (P,), on the input's device;
    with ``return_stats=True`` also a dict of iteration counts.
    """
    a = torch.as_tensor(a)
    b = torch.as_tensor(b, device=a.device)
    if a.ndim != 3 or a.shape[-1] != 3 or a.shape != b.shape:
        raise ValueError(f"emd_approx needs two (P, N, 3) arrays of equal shape, got "
                         f"{tuple(a.shape)} and {tuple(b.shape)}")
    P, N, _ = a.shape
    if P == 0 or N <= 1:
        d = (a - b).norm(dim=-1).double().mean(-1) if N == 1 else torch.zeros(
            P, dtype=torch.float64, device=a.device)
        res = EMDApprox(d, d.clone(), torch.ones(P, dtype=torch.bool, device=a.device))
        return (res, {}) if return_stats else res
    threads = torch.get_num_threads()
    pin = cpu_threads is not None and a.device.type == "cpu" and threads != cpu_threads
    try:
        if pin:
            torch.set_num_threads(cpu_threads)
        with torch.no_grad():
            solver = _Auction(a, b, tol, candidates, eps_decay, max_phases, memory_mb)
            res = solver.run()
    finally:
        if pin:
            torch.set_num_threads(threads)
    return (res, dict(solver.stats, pool=solver.Q)) if return_stats else res


def pairwise_emd(A: Any, B: Any | None = None, exact: bool = False, batch: int = 2048,
                 tol: float = EMD_APPROX_TOL, progress: Progress = None,
                 device: str | torch.device | None = None, return_bound: bool = False,
                 **approx_kwargs):
    """EMD between every cloud of A (S, N, 3) and every cloud of B (R, N, 3).

    Returns an (S, R) float64 numpy matrix. ``B=None``: A against itself, each unordered pair
    computed once (the matrix is symmetric with a zero diagonal).
    exact=False: :func:`emd_approx` (keyword arguments pass through) over chunks of ``batch``
        pairs -- memory: the chunk's points (48 KiB per 2048-point pair) plus the solver's
        pool (``memory_mb``); ``device`` picks where it runs (default: A's device for a tensor,
        else the CPU).
    exact=True: :func:`emd_exact` pair by pair, on the CPU in float64.
    ``return_bound=True`` also returns the largest certified relative error over all pairs
    (0.0 for exact).
    """
    sym = B is None
    if exact:
        Ax = _np_clouds(A, "A")
        Bx = Ax if sym else _np_clouds(B, "B")
    else:
        dev = device if device is not None else (A.device if isinstance(A, torch.Tensor) else "cpu")
        Ax = torch.as_tensor(A).to(device=dev, dtype=torch.float32)
        Bx = Ax if sym else torch.as_tensor(B).to(device=dev, dtype=torch.float32)
    if Ax.ndim != 3 or Ax.shape[-1] != 3 or Ax.shape[1:] != Bx.shape[1:]:
        raise ValueError(f"pairwise_emd needs (S, N, 3) and (R, N, 3), got {tuple(Ax.shape)} "
                         f"and {tuple(Bx.shape)}")
    S, R = Ax.shape[0], Bx.shape[0]
    if sym:
        ii, jj = np.triu_indices(S, k=1)
    else:
        ii, jj = (x.ravel() for x in np.meshgrid(np.arange(S), np.arange(R), indexing="ij"))
    D = np.zeros((S, R))
    worst = 0.0
    tick = _Ticker(progress, len(ii), "EMD")
    if exact:
        for i, j in zip(ii, jj):
            D[i, j] = emd_exact(Ax[i], Bx[j])
            tick(1)
    else:
        for s in range(0, len(ii), batch):
            bi = torch.as_tensor(ii[s:s + batch], device=Ax.device)
            bj = torch.as_tensor(jj[s:s + batch], device=Ax.device)
            res = emd_approx(Ax[bi], Bx[bj], tol, **approx_kwargs)
            D[ii[s:s + batch], jj[s:s + batch]] = res.emd.cpu().numpy()
            worst = max(worst, float(res.rel_error_bound.max().cpu()))
            tick(len(bi))
    if sym:
        D = D + D.T
    return (D, worst) if return_bound else D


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
    shape_unit: per shape, translate the mean (centroid) to the origin and divide by the largest
        point norm, so every shape lies in the unit ball and touches its surface. (DPM3D's
        option of the same name divides by the standard deviation instead; this one is the
        unit-sphere convention of PointFlow-era evaluations.)
    global: one translation (the mean of all points) and one scale (the largest point norm
        after that translation) for the whole collection. To apply the same transform to two
        sets, pass the other one as ``reference``: the statistics are taken over X and
        reference together (so calling it for samples with reference=refs and for refs with
        reference=samples transforms both identically).
    none: a copy of X.
    Degenerate shapes (a single repeated point) are only translated.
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


def _occupancy(X: np.ndarray, resolution: int, bound: float, sphere: bool, count: str) -> np.ndarray:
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
        _, cell = cKDTree(grid).query(X.reshape(-1, 3), k=1)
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
                                 bound: float | None = None, mode: str = "self",
                                 count: str = "points", base: float = 2.0) -> float:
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

    mode="self" (default): bound = 1.0 and the full cube -- the [-1, 1]^3 box that
        ``normalize_clouds(..., "shape_bbox")`` puts every shape in, so no point falls outside;
        the nearest lattice point is per-axis rounding, points outside the cube (other
        normalisations) are clipped onto its faces.
    mode="dpm3d": exactly PointFlow/DPM3D's grid: bound = 0.5 and only the lattice points
        inside the ball of radius 0.5 (``in_unit_sphere=True``). DPM3D evaluates on clouds
        normalised to [-1, 1] (shape_bbox), so most points lie outside that ball; their code
        does not drop them but assigns each to its nearest lattice point (sklearn
        NearestNeighbors), i.e. they pile up on the boundary shell of the ball. This mode does
        the same, for comparability with their published JSD, not because it is a sound
        measurement.
    bound overrides the half-width of the lattice of either mode.
    """
    if mode not in JSD_MODES:
        raise ValueError(f"unknown jsd mode {mode!r}; allowed: {', '.join(JSD_MODES)}")
    if count not in ("points", "clouds"):
        raise ValueError(f"unknown count {count!r}; allowed: points, clouds")
    X, Y = _np_clouds(samples, "samples"), _np_clouds(refs, "refs")
    sphere = mode == "dpm3d"
    if bound is None:
        bound = 0.5 if sphere else 1.0
    p = _occupancy(X, resolution, float(bound), sphere, count)
    q = _occupancy(Y, resolution, float(bound), sphere, count)
    return _jsd(p, q, base)


# ----------------------------------------------------------------------------- all metrics


def compute_all_metrics(samples: Any, refs: Any, normalization: str = "shape_bbox",
                        emd: str = "approx", jsd_mode: str = "self", progress: Progress = None,
                        jsd_resolution: int = 28, emd_tol: float = EMD_APPROX_TOL,
                        emd_device: str | torch.device | None = None, emd_points: int = 0,
                        emd_seed: int = 0) -> dict:
    """All PointFlow-protocol metrics of generated ``samples`` (S, N, 3) against ``refs`` (R, N, 3).

    normalization: see :func:`normalize_clouds` (``global`` uses both sets jointly).
    emd: "approx" (certified :func:`emd_approx`, relative error <= emd_tol), "exact"
        (assignment per pair: ~0.5-2 s per 2048-point pair on a CPU, but faster than "approx"
        below ~1000 points there) or "none" (EMD metrics NaN). The EMD matrix has
        (S + R)(S + R - 1) / 2 pairs: about 20,000 for 100 x 100 shapes, hours on a CPU.
    emd_points: compute EMD on a seeded random subsample of this many points per cloud (drawn
        independently for every cloud, after normalisation, with ``emd_seed``); 0 or at least N
        means all points. CD and JSD always use all points. ``bench/bench_metrics.py`` measures
        the error this costs against all 2048 points and the time it saves.
    jsd_mode: see :func:`jsd_between_point_cloud_sets`.
    Returns raw values: ``MMD-CD`` (squared length), ``COV-CD``, ``1-NNA-CD`` (fractions),
    ``MMD-EMD`` (length), ``COV-EMD``, ``1-NNA-EMD``, ``JSD`` (bits), plus ``protocol``, a dict
    recording how they were computed. :func:`format_table` prints them in the papers' scales.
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
    ss, rr, sr = split(pairwise_chamfer(both, progress=progress))
    out["MMD-CD"], out["COV-CD"], out["1-NNA-CD"] = mmd(sr), coverage(sr), one_nn_accuracy(ss, rr, sr)
    bound = 0.0
    if emd == "none":
        out["MMD-EMD"] = out["COV-EMD"] = out["1-NNA-EMD"] = float("nan")
    else:
        D, bound = pairwise_emd(subsample_points(both, emd_points, emd_seed), exact=emd == "exact", tol=emd_tol,
                                progress=progress, device=emd_device, return_bound=True)
        ss, rr, sr = split(D)
        out["MMD-EMD"], out["COV-EMD"], out["1-NNA-EMD"] = mmd(sr), coverage(sr), one_nn_accuracy(ss, rr, sr)
    out["JSD"] = jsd_between_point_cloud_sets(Xn, Yn, resolution=jsd_resolution, mode=jsd_mode)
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


# (result key, column header, factor to the papers' scale) per metric
PAPER_SCALES = (("MMD-CD", "MMD-CD (x10^3)", 1e3), ("COV-CD", "COV-CD (%)", 100.0),
                ("1-NNA-CD", "1-NNA-CD (%)", 100.0), ("MMD-EMD", "MMD-EMD (x10)", 10.0),
                ("COV-EMD", "COV-EMD (%)", 100.0), ("1-NNA-EMD", "1-NNA-EMD (%)", 100.0),
                ("JSD", "JSD (x10^2)", 100.0))


def paper_scale_cell(value, scale: float) -> str:
    """One table cell: value x scale to 2 decimals, "n/a" for a missing or NaN value."""
    return "n/a" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value * scale:.2f}"


def format_table(result: dict, label: str = "ours") -> str:
    """Markdown table of a :func:`compute_all_metrics` result in the papers' scales:
    CD x 10^3, EMD x 10, JSD x 10^2, COV and 1-NNA in percent."""
    head = "| | " + " | ".join(h for _, h, _ in PAPER_SCALES) + " |"
    rule = "|---|" + "---:|" * len(PAPER_SCALES)
    cells = [paper_scale_cell(result.get(key), scale) for key, _, scale in PAPER_SCALES]
    row = f"| {label} | " + " | ".join(cells) + " |"
    lines = [head, rule, row]
    proto = result.get("protocol")
    if proto:
        emd_note = proto["emd"]
        if proto["emd"] == "approx":
            emd_note += f" (certified rel. error <= {proto['emd_certified_rel_error_max']:.1e})"
        if proto["emd"] != "none" and proto.get("emd_points") and proto["emd_points"] < proto["n_points"]:
            emd_note += f" on a {proto['emd_points']}-point subsample per cloud"
        lines.append("")
        lines.append(f"{proto['name']} protocol: {proto['n_samples']} samples x "
                     f"{proto['n_references']} references x {proto['n_points']} points, "
                     f"normalization={proto['normalization']}, EMD={emd_note}, "
                     f"JSD mode={proto['jsd_mode']} ({proto['jsd_resolution']}^3).")
    return "\n".join(lines)
