"""Certified approximate EMD on the CPU: a compiled epsilon-scaling auction (numba).

Same problem, units and certificate as :func:`trainer.emd.emd_approx` (the torch auction, which
stays the path for GPUs): ``EMD(a, b) = min_sigma mean_i |a_i - b_sigma(i)|`` for two (N, 3)
clouds, returned as the exact float64 cost of an actual permutation together with a proven lower
bound on the exact EMD.

Why a second implementation
---------------------------
The torch auction issues many small tensor operations per bidding round; on a CPU their
dispatch costs more than the arithmetic (about 1.3 s per 2048-point pair in a pool). Here one
pair is one compiled Gauss-Seidel auction (Bertsekas): an unassigned person (a point of ``a``)
scans its row of reduced costs ``C_ij + p_j`` once, takes the object (a point of ``b``) of least
reduced cost and raises its price by the margin to the second best plus ``eps``; the person it
displaces bids next. A scan is two vectorised passes over one float32 row: reduced costs are
non-negative (costs are distances, prices start at 0 and only rise), so their IEEE bit patterns
order like the values and an integer minimum (which compilers vectorise, unlike a float one)
finds the best. About 80 ms per 2048-point pair on one core of the machine in the README,
against 1.6-5.7 s for ``scipy.optimize.linear_sum_assignment``.

The kernels release the GIL, so :func:`pairwise_emd_cpu` runs pairs on threads (one cost matrix,
16 MiB at N = 2048, per thread).

Certificate
-----------
After each epsilon phase, with prices ``p`` (float32) and ``u_i = min_j fl(C_ij + p_j)``, the pair
``(u - delta, -p)`` is dual feasible for the exact (float64) distances, where ``delta`` bounds the
float32 error of a reduced cost: ``delta = 2^-20 (6 R + max p)`` for clouds inside the ball of
radius R about the origin (the float32 rounding of coordinates, differences, squares, the root
and the sum each add at most a few units of 2^-24 of these magnitudes; 2^-20 leaves 16x room).
So ``lower = mean(u) - mean(p) - delta`` is a lower bound on the exact EMD; the nearest-neighbour
mean of either direction (minus delta) is another, and the larger one is kept. The primal is the
float64 cost of the auction's permutation on the float64 input, an upper bound. A pair stops once
``(primal - lower) <= tol * lower``; each phase divides ``eps`` by ``eps_decay`` (and the next
phase's ``eps`` is never below ``tol / 2`` of the current lower bound, so the last phase is not
harder than the tolerance needs).
"""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable, NamedTuple

import numba
import numpy as np

__all__ = ["AuctionResult", "emd_auction_cpu", "pairwise_emd_cpu"]

_INF_BITS = np.int32(0x7F800000)  # bit pattern of float32 +inf
_DELTA_REL = 2.0**-20


@numba.njit(nogil=True, cache=True)
def _cost_matrix(a: np.ndarray, bT: np.ndarray, C: np.ndarray) -> tuple[float, float]:
    """Fill C (N, M) float32 with |a_i - b_j| for a (N, 3) and bT (3, M) float32; returns the
    means of the row minima and of the column minima (float64)."""
    n, m = a.shape[0], bT.shape[1]
    Ci = C.view(np.int32)
    colmin = np.full(m, _INF_BITS, np.int32)
    row_sum = 0.0
    box = np.empty(1, np.int32)
    box_f = box.view(np.float32)
    for i in range(n):
        ax, ay, az = a[i, 0], a[i, 1], a[i, 2]
        row = C[i]
        for j in range(m):
            dx = ax - bT[0, j]
            dy = ay - bT[1, j]
            dz = az - bT[2, j]
            row[j] = np.sqrt(dx * dx + dy * dy + dz * dz)
        bits = Ci[i]
        best = _INF_BITS
        for j in range(m):
            v = bits[j]
            best = min(best, v)
            colmin[j] = min(colmin[j], v)
        box[0] = best
        row_sum += np.float64(box_f[0])
    col_sum = 0.0
    colmin_f = colmin.view(np.float32)
    for j in range(m):
        col_sum += np.float64(colmin_f[j])
    return row_sum / n, col_sum / m


@numba.njit(nogil=True, cache=True, fastmath=True)
def _reduced_row(Crow: np.ndarray, price: np.ndarray, r: np.ndarray, rbits: np.ndarray) -> np.int32:
    """r = Crow + price (float32); returns the bit pattern of min(r)."""
    for j in range(r.shape[0]):
        r[j] = Crow[j] + price[j]
    best = _INF_BITS
    for j in range(r.shape[0]):
        best = min(best, rbits[j])
    return best


@numba.njit(nogil=True, cache=True, fastmath=True)
def _runner_up(rbits: np.ndarray, best: np.int32) -> tuple[np.int32, int, int]:
    """(bit pattern of the least entry other than one occurrence of `best`, how many entries equal
    `best`, the first index of `best`), in one vectorisable pass."""
    n = rbits.shape[0]
    second = _INF_BITS
    count = 0
    first = n
    for j in range(n):
        v = rbits[j]
        eq = v == best
        second = min(second, _INF_BITS if eq else v)
        count += 1 if eq else 0
        first = min(first, j if eq else n)
    return second, count, first


@numba.njit(nogil=True, cache=True)
def _auction(C: np.ndarray, eps0: float, delta: float, lb: float, tol: float, decay: float,
             max_phases: int, asg: np.ndarray) -> tuple[float, int, int]:
    """Epsilon-scaling Gauss-Seidel auction on the float32 cost matrix C (N, N).

    Writes the permutation (person i -> object asg[i]) into asg; returns (certified lower bound
    on the exact EMD, phases, bids). Stops when the float32 primal is within tol of the bound
    (the caller recomputes the primal in float64)."""
    n = C.shape[0]
    price = np.zeros(n, np.float32)
    owner = np.full(n, -1, np.int64)
    asg[:] = -1
    queue = np.arange(n)
    nq = n
    r = np.empty(n, np.float32)
    rbits = r.view(np.int32)
    box = np.empty(1, np.int32)
    box_f = box.view(np.float32)
    u = np.empty(n)
    eps = eps0
    bids = 0
    lower = lb
    for phase in range(max_phases):
        e32 = np.float32(eps)
        while nq > 0:
            nq -= 1
            i = queue[nq]
            best = _reduced_row(C[i], price, r, rbits)
            second, count, j1 = _runner_up(rbits, best)
            b1 = r[j1]
            box[0] = second
            b2 = b1 if count > 1 else box_f[0]
            bids += 1
            price[j1] += b2 - b1 + e32
            prev = owner[j1]
            owner[j1] = i
            asg[i] = j1
            if prev >= 0:
                asg[prev] = -1
                queue[nq] = prev
                nq += 1
        primal = 0.0
        for i in range(n):
            box[0] = _reduced_row(C[i], price, r, rbits)
            u[i] = box_f[0]
            primal += np.float64(C[i, asg[i]])
        primal /= n
        pmax = 0.0
        psum = 0.0
        for j in range(n):
            psum += np.float64(price[j])
            pmax = max(pmax, np.float64(price[j]))
        dual = u.mean() - psum / n - delta - _DELTA_REL * pmax
        lower = max(dual, lb)
        if primal - lower <= tol * lower or primal <= delta or phase + 1 == max_phases:
            return lower, phase + 1, bids
        eps = max(eps / decay, 0.5 * tol * lower)
        e32 = np.float32(eps)
        for i in range(n):
            j = asg[i]
            if C[i, j] + price[j] - u[i] > eps:
                asg[i] = -1
                owner[j] = -1
                queue[nq] = i
                nq += 1
    return lower, max_phases, bids


class AuctionResult(NamedTuple):
    """One pair: ``emd`` the float64 cost of the returned permutation (an upper bound on the
    exact EMD), ``lower_bound`` a certified lower bound, ``assignment`` (N,) int64 (point i of
    ``a`` goes to point ``assignment[i]`` of ``b``), ``phases`` and ``bids`` the auction's work."""

    emd: float
    lower_bound: float
    assignment: np.ndarray
    phases: int
    bids: int

    @property
    def rel_error_bound(self) -> float:
        """Certified bound on (emd - exact) / exact (0 where both are 0)."""
        gap = self.emd - self.lower_bound
        return gap / self.lower_bound if gap > 0 else 0.0


class _Workspace:
    """The buffers of one thread: a float32 (N, N) cost matrix and the assignment."""

    def __init__(self, n: int):
        self.C = np.empty((n, n), np.float32)
        self.asg = np.empty(n, np.int64)


def _solve(a: np.ndarray, b: np.ndarray, tol: float, eps_decay: float, max_phases: int,
           ws: _Workspace) -> AuctionResult:
    n = a.shape[0]
    a32 = np.ascontiguousarray(a, dtype=np.float32)
    bT32 = np.ascontiguousarray(b.T, dtype=np.float32)
    row_nn, col_nn = _cost_matrix(a32, bT32, ws.C)
    radius = float(max(np.abs(a).max(), np.abs(b).max()))
    delta = _DELTA_REL * 6.0 * radius
    lb = max(row_nn, col_nn) - delta
    scale = max(row_nn, col_nn)
    if scale <= 0:  # every point has an exact twin: an absolute scale
        scale = 1e-3 * radius if radius > 0 else 1.0
    lower, phases, bids = _auction(ws.C, scale, delta, max(lb, 0.0), tol, eps_decay, max_phases, ws.asg)
    asg = ws.asg.copy()
    emd = float(np.sqrt(((a - b[asg]) ** 2).sum(1)).mean())
    return AuctionResult(emd, min(max(lower, 0.0), emd), asg, phases, bids)


def _check_pair(a: Any, b: Any) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.ndim != 2 or a.shape[-1] != 3 or a.shape != b.shape:
        raise ValueError(f"EMD needs two equal-size (N, 3) clouds, got {a.shape} and {b.shape}")
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        raise ValueError("EMD needs finite coordinates (got NaN or inf)")
    return a, b


def emd_auction_cpu(a: Any, b: Any, tol: float = 1e-2, *, eps_decay: float = 8.0,
                    max_phases: int = 12) -> AuctionResult:
    """Certified approximate EMD of one pair of (N, 3) clouds; see the module docstring.

    tol: each pair stops once (emd - lower_bound) <= tol * lower_bound, so emd is at most
         (1 + tol) times the exact EMD (measured errors are about 5x smaller than the bound).
    eps_decay: division of epsilon between phases; max_phases: cap (only reached when the bound
         cannot be met, e.g. clouds whose points all have exact twins; the bound stays honest).
    """
    a, b = _check_pair(a, b)
    n = a.shape[0]
    if n <= 1:
        d = float(np.linalg.norm(a - b, axis=1).mean()) if n else 0.0
        return AuctionResult(d, d, np.zeros(n, np.int64), 0, 0)
    return _solve(a, b, tol, eps_decay, max_phases, _Workspace(n))


def pairwise_emd_cpu(A: np.ndarray, B: np.ndarray, rows: np.ndarray, cols: np.ndarray, tol: float = 1e-2,
                     threads: int = 1, tick: Callable[[int], None] | None = None, *, eps_decay: float = 8.0,
                     max_phases: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """EMD of the pairs (A[rows[p]], B[cols[p]]) for clouds A (S, N, 3) and B (R, N, 3).

    threads: worker threads (-1 = every core); each holds one (N, N) float32 cost matrix.
    tol, eps_decay, max_phases: as in :func:`emd_auction_cpu`.
    tick: called with 1 after each pair (progress). Returns (emd, lower_bound), each (P,) float64.
    """
    A = np.asarray(A, dtype=np.float64)
    B = np.asarray(B, dtype=np.float64)
    for X, name in ((A, "A"), (B, "B")):
        if not np.isfinite(X).all():
            bad = int(np.argwhere(~np.isfinite(X).all(axis=(1, 2)))[0, 0])
            raise ValueError(f"EMD needs finite coordinates: cloud {bad} of {name} has NaN or inf")
    P = len(rows)
    emd = np.zeros(P)
    lower = np.zeros(P)
    n = A.shape[1]
    if P == 0:
        return emd, lower
    workers = (os.cpu_count() or 1) if threads == -1 else max(1, int(threads))
    workers = min(workers, P)
    if n <= 1:
        for p in range(P):
            res = emd_auction_cpu(A[rows[p]], B[cols[p]], tol, eps_decay=eps_decay, max_phases=max_phases)
            emd[p], lower[p] = res.emd, res.lower_bound
            if tick:
                tick(1)
        return emd, lower

    def work(part: np.ndarray) -> None:
        ws = _Workspace(n)
        for p in part:
            res = _solve(A[rows[p]], B[cols[p]], tol, eps_decay, max_phases, ws)
            emd[p], lower[p] = res.emd, res.lower_bound
            if tick:
                tick(1)

    if workers == 1:
        work(np.arange(P))
    else:
        # Interleaved shares: neighbouring pairs cost alike, so the threads finish together.
        with ThreadPoolExecutor(workers) as pool:
            for f in [pool.submit(work, np.arange(w, P, workers)) for w in range(workers)]:
                f.result()
    return emd, lower
