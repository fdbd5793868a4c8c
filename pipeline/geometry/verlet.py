"""Exact nearest neighbours of shapes that move a little per step: Verlet lists (molecular dynamics).

A DDK run asks three neighbour questions at each of its thousands of steps: the nearest target
point of every vertex (forward), the nearest vertex of every target point (reverse) and the k
nearest other vertices of every vertex (the potential). Between two steps a vertex moves a tiny
fraction of the distances involved, so most answers can be proven unchanged from a short list
of candidates kept from an earlier step, instead of searched again.

Every row (a query) keeps the candidates within a radius of where it was when its list was built
(the exact k-th distance then, plus a margin for the motion since); scanning the list is exact
while the motion stays within the margin. Here ``s`` is a skin and displacements are measured
from the positions when a row's list was built (queries) or when the moving cloud was last
snapshotted (``x0``, for the reference side):

* forward (fixed targets): the list of vertex i holds the targets within ``r_i + 2 s_i`` of it;
  while it has moved at most ``s_i`` its nearest target is within ``r_i + s_i`` and in the list.
  ``s_i`` follows the vertex's own speed, so a far, fast vertex gets a wide margin.
* reverse and self (a moving cloud x): the vertices that have moved more than ``s`` from ``x0``
  are the *outliers* O, scanned by every row besides its list. Any other vertex moved at most
  ``2 s`` between a row's build and now, so a vertex in neither list nor O lies beyond
  ``r + 2 s`` (reverse; list radius ``r + 4 s``) or ``r + 4 s`` (self; radius ``r + 8 s``, the
  query moves too) of the query. A row whose k-th distance over list and O is within that
  bound is exact; any other row, and every outlier's own self row, is searched afresh. When
  O grows past a few percent of the vertices, ``x0`` is retaken and every list rebuilt.

Fresh searches and list builds use :mod:`.grid_nn`; the scans are compiled (numba). Answers are
those of an exact search (up to the order of exact ties); squared distances are float64 of
the float64 coordinates.
"""

from __future__ import annotations

import numba
import numpy as np

from .grid_nn import UniformGrid, _insert

# A skin lasts about this many steps of the motion measured when it is chosen.
SKIN_STEPS = 12.0
# Rebuild all reverse and self lists once more than this fraction of the vertices are outliers.
MAX_OUTLIER_FRACTION = 0.01
_SLACK = 1e-9  # relative; keeps a rounding of a radius from dropping a candidate


@numba.njit(nogil=True, cache=True)
def _scan(queries, points, offsets, cand, extra, k, self_ids, bound2, out_idx, out_d2, ok):
    """k best of each query over its list and the `extra` points; ok[q] = k-th <= bound2[q]."""
    skip_self = self_ids.shape[0] == queries.shape[0]
    for q in range(queries.shape[0]):
        p0, p1, p2 = queries[q, 0], queries[q, 1], queries[q, 2]
        me = self_ids[q] if skip_self else -1
        for s in range(k):
            out_d2[q, s] = np.inf
            out_idx[q, s] = -1
        n = 0
        for c in range(offsets[q], offsets[q + 1] + extra.shape[0]):
            from_list = c < offsets[q + 1]
            j = cand[c] if from_list else extra[c - offsets[q + 1]]
            if j == me:
                continue
            d = (p0 - points[j, 0]) ** 2 + (p1 - points[j, 1]) ** 2 + (p2 - points[j, 2]) ** 2
            if not from_list:  # an outlier may be in the list too
                seen = False
                for s in range(n):
                    if out_idx[q, s] == j:
                        seen = True
                if seen:
                    continue
            n = _insert(q, j, d, n, k, out_idx, out_d2)
        ok[q] = n == k and out_d2[q, k - 1] <= bound2[q]


@numba.njit(nogil=True, cache=True)
def _merge_rows(offsets, cand, rows, new_offsets, new_cand):
    """CSR lists with row rows[r]'s list replaced by new_cand[new_offsets[r]:new_offsets[r+1]]."""
    n = offsets.shape[0] - 1
    repl = np.full(n, -1, np.int64)
    for r in range(rows.shape[0]):
        repl[rows[r]] = r
    out_off = np.empty(n + 1, np.int64)
    out_off[0] = 0
    for i in range(n):
        r = repl[i]
        size = offsets[i + 1] - offsets[i] if r < 0 else new_offsets[r + 1] - new_offsets[r]
        out_off[i + 1] = out_off[i] + size
    out = np.empty(out_off[n], np.int64)
    for i in range(n):
        r = repl[i]
        if r < 0:
            out[out_off[i]:out_off[i + 1]] = cand[offsets[i]:offsets[i + 1]]
        else:
            out[out_off[i]:out_off[i + 1]] = new_cand[new_offsets[r]:new_offsets[r + 1]]
    return out_off, out


def _sq_moved(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = a - b
    return np.einsum("ij,ij->i", d, d)


def _level_for(levels: list[UniformGrid], radii: np.ndarray, cells_per_radius: float) -> np.ndarray:
    """Per row, the finest grid whose cells are at least radius / cells_per_radius (the coarsest
    when none is)."""
    sides = np.array([g.cell for g in levels])
    return np.minimum(np.searchsorted(sides * cells_per_radius, radii), len(levels) - 1)


def _within(levels: list[UniformGrid], queries: np.ndarray, radii: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """CSR lists of the points within radii of queries, each row on the grid that suits its radius:
    a ball a few cells wide (fine enough that few points outside it are scanned, coarse enough
    that few cells are visited)."""
    choice = _level_for(levels, radii, 4.0)
    offsets, cand = np.zeros(len(queries) + 1, np.int64), np.zeros(0, np.int64)
    for lv in np.unique(choice):
        rows = np.flatnonzero(choice == lv)
        off, c = levels[lv].within(queries[rows], radii[rows])
        if len(rows) == len(queries):
            return off, c
        offsets, cand = _merge_rows(offsets, cand, rows, off, c)
    return offsets, cand


class ForwardLists:
    """Nearest point of fixed targets (M, 3) for each of V moving points, exact.

    levels: grids over the targets, finest first (cells growing 4x), for fresh searches and list
    builds; min_skin: the smallest margin (units of the points), e.g. a fraction of their spacing.
    """

    def __init__(self, levels: list[UniformGrid], min_skin: float, max_skin: float):
        self.levels = levels
        self.targets = levels[0].points
        self.min_skin, self.max_skin = float(min_skin), float(max_skin)
        self.x0 = None
        self.last_d2 = None
        self.rows_built = 0

    def _build(self, x: np.ndarray, rows: np.ndarray, speed: np.ndarray) -> None:
        q = x[rows]
        # Searched on the grid that suits the distance the row last had (settled within 2 rings of
        # cells; a KD-tree answers what the grid cannot).
        level = _level_for(self.levels, np.sqrt(self.last_d2[rows]) * 1.25, 2.0) if self.last_d2 is not None \
            else np.zeros(len(rows), np.int64)
        d2 = np.empty(len(rows))
        for lv in np.unique(level):
            sub = np.flatnonzero(level == lv)
            d2[sub] = self.levels[lv].query(q[sub], 1)[1][:, 0]
        r = np.sqrt(d2)
        # wide enough to last some steps at the vertex's speed, narrow enough to keep lists short
        skin = np.clip(SKIN_STEPS * speed[rows], self.min_skin, self.max_skin)
        off, cand = _within(self.levels, q, (r + 2 * skin) * (1 + _SLACK))
        if self.x0 is None:
            self.x0, self.skin2, self.offsets, self.cand = x.copy(), skin**2, off, cand
        else:
            self.x0[rows], self.skin2[rows] = q, skin**2
            self.offsets, self.cand = _merge_rows(self.offsets, self.cand, rows, off, cand)
        self.rows_built += len(rows)

    def query(self, x: np.ndarray, speed: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """x (V, 3) float64 -> idx (V,) int64, d2 (V,) float64 of the nearest target.

        speed: (V,) how far each point moved in the last step (sizes the skins of rebuilt lists)."""
        speed = np.zeros(len(x)) if speed is None else speed
        if self.x0 is None or self.x0.shape != x.shape:
            self.x0, self.last_d2 = None, None
            self._build(x, np.arange(len(x)), speed)
        else:
            stale = np.flatnonzero(_sq_moved(x, self.x0) > self.skin2)
            if len(stale):
                self._build(x, stale, speed)
        idx = np.empty((len(x), 1), np.int64)
        d2 = np.empty((len(x), 1))
        ok = np.empty(len(x), np.bool_)
        _scan(x, self.targets, self.offsets, self.cand, np.zeros(0, np.int64), 1, np.zeros(0, np.int64),
              np.full(len(x), np.inf), idx, d2, ok)
        self.last_d2 = d2[:, 0]
        return idx[:, 0], d2[:, 0]


class MovingLists:
    """For a moving cloud x (V, 3): the nearest point of x of each fixed query y (M, 3) (reverse),
    and the k nearest other points of x of every point of x (self), exact."""

    def __init__(self, y: np.ndarray, k: int, cell: float, min_skin: float, max_skin: float):
        self.y = np.ascontiguousarray(y, dtype=np.float64)
        self.k = int(k)
        self.cell = float(cell)
        self.min_skin, self.max_skin = float(min_skin), float(max_skin)
        self.x0 = None
        self._grid_now = None
        self.resets = 0
        self.rows_built = 0

    def _grid(self, x: np.ndarray) -> UniformGrid:
        if self._grid_now is None:
            self._grid_now = UniformGrid(x, self.cell)
        return self._grid_now

    def _reset(self, x: np.ndarray, speed: np.ndarray) -> None:
        self.x0 = x.copy()
        self.s = min(max(SKIN_STEPS * float(np.quantile(speed, 0.98)) if len(speed) else 0.0, self.min_skin), self.max_skin)
        grid = self._grid(x)
        _, d2, _ = grid.query(self.y, 1)
        self.rev_r = np.sqrt(d2[:, 0])
        self.rev_off, self.rev_cand = grid.within(self.y, (self.rev_r + 4 * self.s) * (1 + _SLACK))
        if self.k:
            _, d2k, _ = grid.query(x, self.k, skip_self=True)
            self.self_r = np.sqrt(d2k[:, -1])
            self.self_off, self.self_cand = grid.within(x, (self.self_r + 8 * self.s) * (1 + _SLACK))
        self.resets += 1

    def refresh(self, x: np.ndarray, speed: np.ndarray | None = None) -> None:
        """Take the cloud's new positions x (V, 3) float64; speed (V,): last step's motion."""
        self._grid_now = None
        speed = np.zeros(len(x)) if speed is None else speed
        if self.x0 is None or self.x0.shape != x.shape:
            self._reset(x, speed)
            self.outliers = np.zeros(0, np.int64)
            return
        self.outliers = np.flatnonzero(_sq_moved(x, self.x0) > self.s**2)
        if len(self.outliers) > max(8, MAX_OUTLIER_FRACTION * len(x)):
            self._reset(x, speed)
            self.outliers = np.zeros(0, np.int64)

    def _rebuild(self, x: np.ndarray, rows: np.ndarray, queries: np.ndarray,
                 reverse: bool) -> tuple[np.ndarray, np.ndarray]:
        """Fresh answers (idx, d2) of `rows` and new lists for them."""
        grid = self._grid(x)
        if reverse:
            i, d2, _ = grid.query(queries, 1)
            r = np.sqrt(d2[:, 0])
            off, cand = grid.within(queries, (r + 4 * self.s) * (1 + _SLACK))
            self.rev_r[rows] = r
            self.rev_off, self.rev_cand = _merge_rows(self.rev_off, self.rev_cand, rows, off, cand)
        else:
            i, d2, _ = grid.query(queries, self.k, skip_self=True, self_ids=rows)
            r = np.sqrt(d2[:, -1])
            off, cand = grid.within(queries, (r + 8 * self.s) * (1 + _SLACK))
            self.self_r[rows] = r
            self.self_off, self.self_cand = _merge_rows(self.self_off, self.self_cand, rows, off, cand)
        self.rows_built += len(rows)
        return i, d2

    def reverse(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest point of x (after `refresh(x)`) of every y: idx (M,) int64, d2 (M,) float64."""
        M = len(self.y)
        idx = np.empty((M, 1), np.int64)
        d2 = np.empty((M, 1))
        ok = np.empty(M, np.bool_)
        bound2 = ((self.rev_r + 2 * self.s) * (1 - _SLACK)) ** 2
        _scan(self.y, x, self.rev_off, self.rev_cand, self.outliers, 1, np.zeros(0, np.int64), bound2, idx, d2, ok)
        bad = np.flatnonzero(~ok)
        if len(bad):
            idx[bad], d2[bad] = self._rebuild(x, bad, self.y[bad], reverse=True)
        return idx[:, 0], d2[:, 0]

    def knn(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The k nearest other points of x (after `refresh(x)`): idx (V, k) int64, d2 (V, k)."""
        V, k = len(x), self.k
        idx = np.empty((V, k), np.int64)
        d2 = np.empty((V, k))
        ok = np.empty(V, np.bool_)
        bound2 = ((self.self_r + 4 * self.s) * (1 - _SLACK)) ** 2
        _scan(x, x, self.self_off, self.self_cand, self.outliers, k, np.arange(V, dtype=np.int64), bound2, idx, d2, ok)
        ok[self.outliers] = False  # an outlier's own list was built where it no longer is
        bad = np.flatnonzero(~ok)
        if len(bad):
            idx[bad], d2[bad] = self._rebuild(x, bad, x[bad], reverse=False)
        return idx, d2
