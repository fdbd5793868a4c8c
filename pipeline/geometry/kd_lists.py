"""Exact nearest neighbours of slowly moving points in any dimension, from KD-tree candidate lists.

The face kernel (solver 'arap') matches in six dimensions, position and ``normal_weight`` times
the normal, at each of its hundreds of steps, where a vertex moves a tiny fraction of the point
spacing per step. :mod:`.verlet` answers the gradient kernel's 3-D questions from uniform grids;
this module answers the 6-D ones from cKDTree candidate lists, with the same idea: an answer is
proven unchanged from a short list kept from an earlier step, and searched afresh only where
the proof fails.

* :class:`NearestOfMoving` (forward: fixed references, moving queries). Row i keeps its K
  nearest references when it was last searched, at q0_i, with the K-th distance d_K. Any other
  reference was at least d_K from q0_i, so it is at least ``d_K - |q_i - q0_i|`` from q_i now;
  when the best listed reference is nearer than that, it is the nearest. A failing row is
  searched afresh (and its list rebuilt).
* :class:`NearestInMoving` (reverse: fixed queries, a moving reference cloud). The lists hold the
  K nearest reference points of a snapshot x0 of the cloud; a point has moved at most
  ``D = max_v |x_v - x0_v|`` since, so any unlisted one is at least ``d_K - D`` from the query
  now. A failing row scans every snapshot point within ``d* + D`` of it (d* its best listed
  distance now; the nearest is among them). When more than ``MAX_FAILING_FRACTION`` of the rows
  fail, the snapshot is retaken and every list rebuilt.

Answers are an exact search's (up to the order of exact ties), distances those of the float64
coordinates. Letters: N queries, M references, D dimensions, K list length.
"""

from __future__ import annotations

import numba
import numpy as np
from scipy.spatial import cKDTree

LIST_LENGTH = 8  # K; 8 and 16 timed alike on face runs, 4 searched afresh too often
LEAF_SIZE = 16  # points per leaf of the moving cloud's tree
RESNAPSHOT_SCANS = 1.5  # retake the snapshot once a search scans this many times the points it did after the last
_LEAF_SIZE = 64  # as pipeline.geometry.neighbors
_ROUNDING = 1e-9  # relative; keeps a rounding of a distance from passing a proof it should fail


@numba.njit(nogil=True, cache=True)
def _scan(q, ref, candidates, reach, slack, best_index, best_d2):
    """For every row i: the nearest of ref[candidates[i]] to q[i] (index and squared distance),
    and whether it is proven nearest of all (nearer than reach[i] - slack[i])."""
    N, K = candidates.shape
    D = q.shape[1]
    proven = np.empty(N, dtype=np.bool_)
    for i in range(N):
        best = np.inf
        arg = -1
        for c in range(K):
            j = candidates[i, c]
            d2 = 0.0
            for a in range(D):
                diff = q[i, a] - ref[j, a]
                d2 += diff * diff
            if d2 < best or (d2 == best and j < arg):
                best = d2
                arg = j
        best_index[i] = arg
        best_d2[i] = best
        proven[i] = _proven(best, reach[i], slack[i])
    return proven


@numba.njit(nogil=True, cache=True, inline="always")
def _proven(best_d2, reach, slack):
    bound = reach * (1.0 - _ROUNDING) - slack
    return bound > 0.0 and best_d2 <= bound * bound


def _row_motion(now: np.ndarray, then: np.ndarray) -> np.ndarray:
    diff = now - then
    return np.sqrt(np.einsum("ij,ij->i", diff, diff))


class NearestOfMoving:
    """The nearest of fixed references (M, D) to each of N moving queries, step after step."""

    def __init__(self, references: np.ndarray, tree: cKDTree | None = None, list_length: int = LIST_LENGTH):
        self.references = np.ascontiguousarray(references, dtype=np.float64)
        self.tree = tree if tree is not None else cKDTree(self.references, leafsize=_LEAF_SIZE)
        self.k = min(list_length, len(self.references))
        self.candidates = None
        self.searches = 0  # rows searched afresh, over all calls (for benchmarks and tests)

    def _search(self, q: np.ndarray, rows: np.ndarray) -> None:
        d, i = self.tree.query(q[rows], k=self.k)
        d, i = d.reshape(len(rows), self.k), i.reshape(len(rows), self.k)
        # a list as long as the references holds them all: its proof needs no margin
        self.reach[rows] = d[:, -1] if self.k < len(self.references) else np.inf
        self.candidates[rows] = i
        self.anchor[rows] = q[rows]
        self.searches += len(rows)

    def query(self, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest reference of every query (N, D): (indices (N,) int64, squared distances (N,))."""
        q = np.ascontiguousarray(queries, dtype=np.float64)
        if self.candidates is None or len(self.candidates) != len(q):
            self.candidates = np.empty((len(q), self.k), dtype=np.int64)
            self.reach = np.empty(len(q))
            self.anchor = np.empty_like(q)
            self._search(q, np.arange(len(q)))
        index, d2 = np.empty(len(q), dtype=np.int64), np.empty(len(q))
        proven = _scan(q, self.references, self.candidates, self.reach, _row_motion(q, self.anchor), index, d2)
        failing = np.flatnonzero(~proven)
        if failing.size:
            self._search(q, failing)  # a fresh list holds the nearest first
            index[failing] = self.candidates[failing, 0]
            d2[failing] = _d2(q[failing], self.references[index[failing]])
        return index, d2


@numba.njit(nogil=True, cache=True)
def _build_tree(points, leaf_size):
    """A KD-tree over points (V, D): (order (V,) the points by leaf, first/stop (n,) each node's
    range of order, child (n, 2) its children (-1: a leaf), box_lo/box_hi (n, D) its bounding
    box). Children come after their parent, so a reverse sweep over the nodes is bottom-up."""
    V, D = points.shape
    n_max = 2 * (V // max(leaf_size // 2, 1) + 1)
    first = np.empty(n_max, dtype=np.int64)
    stop = np.empty(n_max, dtype=np.int64)
    child = np.full((n_max, 2), -1, dtype=np.int64)
    box_lo = np.empty((n_max, D))
    box_hi = np.empty((n_max, D))
    order = np.arange(V)
    first[0], stop[0] = 0, V
    n = 1
    todo = [0]
    while len(todo):
        node = todo.pop()
        a, b = first[node], stop[node]
        for d in range(D):
            lo, hi = np.inf, -np.inf
            for c in range(a, b):
                v = points[order[c], d]
                lo = min(lo, v)
                hi = max(hi, v)
            box_lo[node, d], box_hi[node, d] = lo, hi
        if b - a <= leaf_size:
            continue
        split = 0
        for d in range(1, D):
            if box_hi[node, d] - box_lo[node, d] > box_hi[node, split] - box_lo[node, split]:
                split = d
        part = order[a:b]
        order[a:b] = part[np.argsort(points[part, split], kind="mergesort")]
        m = (a + b) // 2
        for half, (lo_c, hi_c) in enumerate(((a, m), (m, b))):
            first[n], stop[n] = lo_c, hi_c
            child[node, half] = n
            todo.append(n)
            n += 1
    return order, first[:n], stop[:n], child[:n], box_lo[:n], box_hi[:n]


@numba.njit(nogil=True, cache=True)
def _node_motion(motion, order, first, stop, child):
    """The farthest motion (since the snapshot) of the points under every node."""
    n = first.shape[0]
    out = np.zeros(n)
    for node in range(n - 1, -1, -1):
        if child[node, 0] < 0:
            m = 0.0
            for c in range(first[node], stop[node]):
                m = max(m, motion[order[c]])
            out[node] = m
        else:
            out[node] = max(out[child[node, 0]], out[child[node, 1]])
    return out


@numba.njit(nogil=True, cache=True, inline="always")
def _box_bound(q, i, box_lo, box_hi, node, node_motion):
    """A lower bound on the squared distance from q[i] to the points under node now: their
    snapshot box's distance less their farthest motion since (0 when that is negative)."""
    gap2 = 0.0
    for a in range(q.shape[1]):
        g = max(box_lo[node, a] - q[i, a], q[i, a] - box_hi[node, a], 0.0)
        gap2 += g * g
    reach = np.sqrt(gap2) - node_motion[node]
    return reach * reach * (1.0 - _ROUNDING) if reach > 0.0 else 0.0


@numba.njit(nogil=True, cache=True)
def _moving_nearest(q, x, order, first, stop, child, box_lo, box_hi, node_motion, index, d2):
    """The nearest point of x (V, D) to every q (N, D), from the tree of x's snapshot: a node's
    points are at least (the distance to its snapshot box) - (their farthest motion) from q.
    index (N,) holds a start (the last answer, any point will do) and is overwritten with the
    answer, d2 (N,) with its squared distance. Returns the points scanned."""
    N, D = q.shape
    scanned = 0
    stack = np.empty(128, dtype=np.int64)
    bound = np.empty(128)
    for i in range(N):
        best_j = index[i]
        best = 0.0
        for a in range(D):
            diff = q[i, a] - x[best_j, a]
            best += diff * diff
        stack[0] = 0
        bound[0] = 0.0
        top = 1
        while top:
            top -= 1
            node = stack[top]
            if bound[top] > best:  # the bound of a node is computed once, when it is pushed
                continue
            if child[node, 0] < 0:
                for c in range(first[node], stop[node]):
                    j = order[c]
                    e = 0.0
                    for a in range(D):
                        diff = q[i, a] - x[j, a]
                        e += diff * diff
                    if e < best or (e == best and j < best_j):
                        best = e
                        best_j = j
                scanned += stop[node] - first[node]
            else:
                c0, c1 = child[node, 0], child[node, 1]
                b0 = _box_bound(q, i, box_lo, box_hi, c0, node_motion)
                b1 = _box_bound(q, i, box_lo, box_hi, c1, node_motion)
                if b0 < b1:  # the nearer child last, so it is searched first
                    c0, c1, b0, b1 = c1, c0, b1, b0
                if b0 <= best:
                    stack[top], bound[top] = c0, b0
                    top += 1
                if b1 <= best:
                    stack[top], bound[top] = c1, b1
                    top += 1
        index[i] = best_j
        d2[i] = best
    return scanned


class NearestInMoving:
    """The nearest of a moving cloud (V, D) to each of N fixed queries, step after step."""

    def __init__(self, queries: np.ndarray, leaf_size: int = LEAF_SIZE):
        self.queries = np.ascontiguousarray(queries, dtype=np.float64)
        self.leaf_size = leaf_size
        self.snapshot = None
        self.rebuilds = 0  # snapshots taken, over all calls (for benchmarks and tests)

    def _rebuild(self, x: np.ndarray) -> None:
        self.snapshot = x.copy()
        self.tree = _build_tree(self.snapshot, self.leaf_size)
        self.rebuilds += 1
        self.fresh_scans = None

    def query(self, cloud: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest point of cloud (V, D) to every query: (indices (N,) int64, squared distances (N,))."""
        x = np.ascontiguousarray(cloud, dtype=np.float64)
        if self.snapshot is None or self.snapshot.shape != x.shape:
            self._rebuild(x)
            self.index = np.zeros(len(self.queries), dtype=np.int64)
        order, first, stop, child, lo, hi = self.tree
        motion = _row_motion(x, self.snapshot)
        index, d2 = self.index.copy(), np.empty(len(self.queries))
        scanned = _moving_nearest(self.queries, x, order, first, stop, child, lo, hi,
                                  _node_motion(motion, order, first, stop, child), index, d2)
        if self.fresh_scans is None:
            self.fresh_scans = scanned
        elif scanned > RESNAPSHOT_SCANS * self.fresh_scans:
            # the motion since the snapshot has loosened the bounds: retake it for the next step
            self._rebuild(x)
            self.fresh_scans = None
        self.index = index
        return index, d2


def _d2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    diff = a - b
    return np.einsum("ij,ij->i", diff, diff)
