"""Earth Mover's distance (EMD) between point clouds: exact and certified approximate.

Shapes and units
----------------
* A *cloud* is an ``(N, 3)`` array; a *set* of clouds is ``(S, N, 3)``; the batched
  approximation takes ``P`` pairs as two ``(P, N, 3)`` arrays, pair ``p`` being
  ``(a[p], b[p])``. EMD needs equal-size clouds.
* ``EMD(a, b) = min_sigma mean_i |a_i - b_sigma(i)|`` over permutations ``sigma`` of equal-size
  clouds -- Euclidean (not squared) ground distance, averaged over the points (PointFlow's
  ``match_cost / N``). Units: length.

Three paths
-----------
* :func:`emd_exact`: the optimal assignment (``scipy.optimize.linear_sum_assignment``) on the
  (N, N) matrix of Euclidean distances, one pair at a time, on the CPU in float64.
* :func:`emd_approx`: a batched torch epsilon-scaled auction (``_Auction``) on any device, in
  float32, that returns, for every pair, a certified bound on its own error. The GPU path.
* :func:`trainer.emd_cpu.emd_auction_cpu`: the same certified auction compiled for the CPU
  (numba), one pair per thread: about 20x faster than the torch auction on a CPU.
  :func:`pairwise_emd` builds the (S, R) matrix of a set from any of them (the compiled one for
  the approximation on a CPU, the torch one on other devices).

What "certified" means
----------------------
For every pair the approximation returns the cost of an actual permutation (so ``emd`` is an
upper bound on the exact EMD) together with a lower bound proven from the auction's dual
prices and the epsilon-complementary-slackness bound (:class:`EMDApprox`). Their gap bounds the
relative error: ``(emd - lower_bound) / lower_bound``. Each pair stops once that bound is at
most ``tol`` (default :data:`EMD_APPROX_TOL`, 1%); measured errors are 10-100x smaller.
"""
from __future__ import annotations

import threading
from typing import Any, NamedTuple

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist as _scipy_cdist

from ._clouds import Progress, _np_clouds, _Ticker

__all__ = [
    "EMD_APPROX_TOL",
    "EMDApprox",
    "emd_exact",
    "emd_approx",
    "pairwise_emd",
]

# Default certified relative-error tolerance of emd_approx: every returned value is proven to
# be within this fraction above the exact EMD (measured errors are 10-100x smaller).
EMD_APPROX_TOL = 1e-2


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
                 threads: int = 1, **approx_kwargs):
    """EMD between every cloud of A (S, N, 3) and every cloud of B (R, N, 3).

    Returns an (S, R) float64 numpy matrix. ``B=None``: A against itself, each unordered pair
    computed once (the matrix is symmetric with a zero diagonal).
    exact=False, on the CPU (``device`` None or "cpu", numpy or CPU-tensor input): the compiled
        auction :func:`trainer.emd_cpu.pairwise_emd_cpu` on ``threads`` threads (-1 = every core;
        16 MiB of cost matrix per thread at N = 2048), same certificate as :func:`emd_approx`.
    exact=False on another device (a CUDA tensor, or ``device="cuda"``): :func:`emd_approx`, the
        batched torch auction (keyword arguments pass through), over chunks of ``batch`` pairs --
        memory: the chunk's points (48 KiB per 2048-point pair) plus its pool (``memory_mb``).
    exact=True: :func:`emd_exact` pair by pair, on the CPU in float64.
    ``return_bound=True`` also returns the largest certified relative error over all pairs
    (0.0 for exact).
    """
    sym = B is None
    dev = None
    if not exact:
        dev = torch.device(device if device is not None else (A.device if isinstance(A, torch.Tensor) else "cpu"))
    on_cpu = exact or dev.type == "cpu"
    if on_cpu:
        Ax = _np_clouds(A, "A")
        Bx = Ax if sym else _np_clouds(B, "B")
    else:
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
    elif on_cpu:
        from .emd_cpu import pairwise_emd_cpu

        lock = threading.Lock()

        def locked_tick(n: int) -> None:
            with lock:
                tick(n)

        emd, lower = pairwise_emd_cpu(Ax, Bx, ii, jj, tol, threads=threads, tick=locked_tick,
                                      **{k: v for k, v in approx_kwargs.items() if k in ("eps_decay", "max_phases")})
        D[ii, jj] = emd
        gap = emd - lower
        if len(gap):
            worst = float(np.where(gap > 0, gap / np.maximum(lower, 1e-300), 0.0).max())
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
