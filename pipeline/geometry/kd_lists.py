"""Exact nearest neighbours of slowly moving points in any dimension, from candidate lists.

The face kernel (solver 'arap') matches in six dimensions, position and ``normal_weight`` times
the normal, at each of its hundreds of steps, where a vertex moves a tiny fraction of the point
spacing per step. :mod:`.verlet` answers the gradient kernel's 3-D questions from uniform grids;
this module answers the 6-D ones from KD-tree candidate lists, with the same idea: an answer is
proven unchanged from a short list kept from an earlier step, and searched afresh only where
the proof fails.

* :class:`NearestOfMoving` (forward: fixed references, moving queries). Row i keeps its K
  nearest references when it was last searched, at q0_i, with the K-th distance d_K. Any other
  reference was at least d_K from q0_i, so it is at least ``d_K - |q_i - q0_i|`` from q_i now;
  when the best listed reference is nearer than that, it is the nearest. A failing row is
  searched afresh (and its list rebuilt).
* :class:`NearestInMoving` (reverse: fixed queries, a moving reference cloud). The lists hold the
  K nearest points of a snapshot x0 of the cloud. A few fast points would fail every proof, so
  the ``FAST_FRACTION`` that moved most since are offered to every query they are nearer to,
  through a tree over the queries; every other point moved at most tau (the largest of their
  motions), so it is at least ``d_K - tau`` from the query now, and a query whose best is nearer
  than that is proven. The unproven queries are searched in a KD-tree of the snapshot whose
  boxes are widened by their points' farthest motion. When more than ``MAX_SEARCHED_FRACTION``
  of the queries need that, the snapshot is retaken and every list rebuilt.

Answers are an exact search's (up to the order of exact ties), distances those of the float64
coordinates. Letters: N queries, M references, D dimensions, K list length.
"""

from __future__ import annotations

import numba
import numpy as np
from scipy.spatial import cKDTree

from .neighbors import _LEAF_SIZE

LIST_LENGTH = 8  # K; 6, 8 and 12 timed alike on 300-step face runs
LEAF_SIZE = 16  # points per leaf of the trees over the queries and the moving cloud's snapshot
FAST_FRACTION = 0.05  # of the moving points: those that moved most, offered to the queries one by one
MAX_SEARCHED_FRACTION = 0.1  # of the reverse queries searched in the tree, before the snapshot is retaken
_ROUNDING = 1e-9  # relative; keeps a rounding of a distance from passing a proof it should fail


@numba.njit(nogil=True, cache=True, inline="always")
def _sq_dist(a, i, b, j):
    """|a[i] - b[j]|^2 over the rows' D coordinates."""
    e = 0.0
    for k in range(a.shape[1]):
        diff = a[i, k] - b[j, k]
        e += diff * diff
    return e


@numba.njit(nogil=True, cache=True)
def _scan(q, ref, candidates, reach, slack, best_index, best_d2):
    """For every row i: the nearest of ref[candidates[i]] to q[i] (index and squared distance),
    and whether it is proven nearest of all (nearer than reach[i] - slack[i])."""
    N, K = candidates.shape
    proven = np.empty(N, dtype=np.bool_)
    for i in range(N):
        best = np.inf
        arg = -1
        for c in range(K):
            j = candidates[i, c]
            d2 = _sq_dist(q, i, ref, j)
            if d2 < best or (d2 == best and j < arg):
                best = d2
                arg = j
        best_index[i] = arg
        best_d2[i] = best
        proven[i] = _proven(best, reach[i], slack[i])
    return proven


@numba.njit(nogil=True, cache=True, inline="always")
def _proven(best_d2, reach, slack):
    """best_d2 is nearer than every point beyond reach less slack (the proof of every list)."""
    bound = reach * (1.0 - _ROUNDING) - slack
    return bound > 0.0 and best_d2 <= bound * bound


@numba.njit(nogil=True, cache=True)
def _all_proven(best_d2, reach, slack):
    """_proven for every row (N,), with one slack for all."""
    out = np.empty(best_d2.shape[0], dtype=np.bool_)
    for i in range(best_d2.shape[0]):
        out[i] = _proven(best_d2[i], reach[i], slack)
    return out


def _row_motion(now: np.ndarray, then: np.ndarray) -> np.ndarray:
    return np.sqrt(_d2(now, then))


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
def _node_max(values, order, first, stop, child):
    """The largest of values (one per point) under every node (the farthest motion since the
    snapshot, the largest squared distance of a query's answer)."""
    n = first.shape[0]
    out = np.zeros(n)
    for node in range(n - 1, -1, -1):
        if child[node, 0] < 0:
            m = 0.0
            for c in range(first[node], stop[node]):
                m = max(m, values[order[c]])
            out[node] = m
        else:
            out[node] = max(out[child[node, 0]], out[child[node, 1]])
    return out


@numba.njit(nogil=True, cache=True, inline="always")
def _box_gap2(p, i, box_lo, box_hi, node):
    """The squared distance from p[i] to node's bounding box (0 inside it)."""
    gap2 = 0.0
    for a in range(p.shape[1]):
        g = max(box_lo[node, a] - p[i, a], p[i, a] - box_hi[node, a], 0.0)
        gap2 += g * g
    return gap2


@numba.njit(nogil=True, cache=True, inline="always")
def _box_bound(q, i, box_lo, box_hi, node, node_motion):
    """A lower bound on the squared distance from q[i] to the points under node now: their
    snapshot box's distance less their farthest motion since (0 when that is negative)."""
    reach = np.sqrt(_box_gap2(q, i, box_lo, box_hi, node)) - node_motion[node]
    return reach * reach * (1.0 - _ROUNDING) if reach > 0.0 else 0.0


@numba.njit(nogil=True, cache=True)
def _moving_nearest(q, rows, x, order, first, stop, child, box_lo, box_hi, node_motion, index, d2):
    """The nearest point of x (V, D) to every q (N, D), from the tree of x's snapshot: a node's
    points are at least (the distance to its snapshot box) - (their farthest motion) from q.
    Only the given rows of q are searched; index (N,) holds their starts (an earlier answer, any
    point will do) and is overwritten with the answers, d2 (N,) with their squared distances."""
    stack = np.empty(128, dtype=np.int64)
    bound = np.empty(128)
    for i in rows:
        best_j = index[i]
        best = _sq_dist(q, i, x, best_j)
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
                    e = _sq_dist(q, i, x, j)
                    if e < best or (e == best and j < best_j):
                        best = e
                        best_j = j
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


@numba.njit(nogil=True, cache=True)
def _offer(points, x, q, order, first, stop, child, box_lo, box_hi, node_d2, index, d2):
    """Offer every point x[points] to the queries q it is nearer to than their answers so far
    (index, d2 updated; ties to the lower index), from the queries' tree, whose nodes hold the
    largest d2 below them (node_d2, squared): a node farther than that from a point is skipped."""
    stack = np.empty(128, dtype=np.int64)
    for v in points:
        stack[0] = 0
        top = 1
        while top:
            top -= 1
            node = stack[top]
            if _box_gap2(x, v, box_lo, box_hi, node) * (1.0 - _ROUNDING) > node_d2[node]:
                continue
            if child[node, 0] < 0:
                for c in range(first[node], stop[node]):
                    i = order[c]
                    e = _sq_dist(q, i, x, v)
                    if e < d2[i] or (e == d2[i] and v < index[i]):
                        d2[i] = e
                        index[i] = v
            else:
                stack[top] = child[node, 0]
                stack[top + 1] = child[node, 1]
                top += 2


class NearestInMoving:
    """The nearest of a moving cloud (V, D) to each of N fixed queries, step after step.

    Each query keeps its K nearest points of a snapshot of the cloud. Per call, the points that
    moved most since (``FAST_FRACTION`` of them, every one that moved more than tau) are offered
    to every query they are nearer to, through a tree over the queries; any other point moved at
    most tau, so a query whose best is nearer than its K-th snapshot distance less tau is proven.
    The rest are searched in the snapshot's tree, whose nodes are widened by their points'
    motion. Once more than ``MAX_SEARCHED_FRACTION`` of the queries need that, the snapshot is
    retaken.
    """

    def __init__(self, queries: np.ndarray, list_length: int = LIST_LENGTH, leaf_size: int = LEAF_SIZE):
        self.queries = np.ascontiguousarray(queries, dtype=np.float64)
        self.query_tree = _build_tree(self.queries, leaf_size)
        self.list_length = list_length
        self.leaf_size = leaf_size
        self.snapshot = None
        self.rebuilds = 0  # snapshots taken, over all calls (for benchmarks and tests)
        self.searched = 0  # queries searched in the snapshot's tree, over all calls

    def _rebuild(self, x: np.ndarray) -> None:
        self.snapshot = x.copy()
        self.tree = _build_tree(self.snapshot, self.leaf_size)
        self.k = min(self.list_length, len(x))
        d, i = cKDTree(self.snapshot, leafsize=_LEAF_SIZE).query(self.queries, k=self.k)
        d, i = d.reshape(len(self.queries), self.k), i.reshape(len(self.queries), self.k)
        self.reach = d[:, -1].copy() if self.k < len(x) else np.full(len(self.queries), np.inf)
        self.candidates = np.ascontiguousarray(i)
        self.rebuilds += 1

    def query(self, cloud: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest point of cloud (V, D) to every query: (indices (N,) int64, squared distances (N,))."""
        x = np.ascontiguousarray(cloud, dtype=np.float64)
        if self.snapshot is None or self.snapshot.shape != x.shape:
            self._rebuild(x)
        result = self._query(x)
        if result is None:
            self._rebuild(x)
            result = self._query(x)
        return result

    def _query(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        motion = _row_motion(x, self.snapshot)
        n_fast = min(int(FAST_FRACTION * len(x)), len(x) - 1)
        order = np.argpartition(motion, len(x) - 1 - n_fast)
        tau = float(motion[order[len(x) - 1 - n_fast]])
        index, d2 = np.empty(len(self.queries), dtype=np.int64), np.empty(len(self.queries))
        _scan(self.queries, x, self.candidates, self.reach, np.zeros(len(self.queries)), index, d2)
        if n_fast:
            q_order, q_first, q_stop, q_child, q_lo, q_hi = self.query_tree
            _offer(order[len(x) - n_fast:], x, self.queries, q_order, q_first, q_stop, q_child, q_lo, q_hi,
                   _node_max(d2, q_order, q_first, q_stop, q_child), index, d2)
        unproven = np.flatnonzero(~_all_proven(d2, self.reach, tau))
        if unproven.size > MAX_SEARCHED_FRACTION * len(self.queries) and tau > 0:  # tau = 0: just taken
            return None
        if unproven.size:
            t_order, t_first, t_stop, t_child, t_lo, t_hi = self.tree
            _moving_nearest(self.queries, unproven, x, t_order, t_first, t_stop, t_child, t_lo, t_hi,
                            _node_max(motion, t_order, t_first, t_stop, t_child), index, d2)
            self.searched += unproven.size
        return index, d2


def _d2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    diff = a - b
    return np.einsum("ij,ij->i", diff, diff)
