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
  since it was taken are the *outliers* O (one stays in O until ``x0`` is retaken), scanned by
  every row besides its list. Any other vertex is at most ``m_then`` from x0 when a row's list
  was built and at most ``m_now`` now (the farthest non-outliers then and now, both at most
  ``s``), so it moved at most ``m_then + m_now`` since. With list radius ``r + a s``
  (``REVERSE_REACH``, ``SELF_REACH``), a vertex in neither list nor O lies beyond
  ``r + a s - m_then - m_now`` of the query (less the query's own motion for self rows). A row
  whose k-th distance over list and O is within that bound is exact; any other row, and every
  outlier's own self row, is searched afresh. When O grows past 1% of the vertices, ``x0`` is
  retaken and every list rebuilt.

A forward row that moves faster than the widest margin lasts (the sphere's first shrink toward a
target far inside it) keeps no list: its nearest comes from the KD-tree, again at its next step.
Every row's list lives in one pooled buffer (`RowLists`): a rebuilt row's new list is appended,
so a step that rebuilds a few rows costs theirs, not a rewrite of every row.

A list is stored in bands of its build distances (`UniformGrid.within`), so a scan stops at the
first band whose build radius, less the most any entry can have come nearer since, is beyond
the k-th best found: most rows read only their first band.

Fresh searches and list builds use :mod:`.grid_nn`; the scans are compiled (numba). Answers are
those of an exact search (up to the order of exact ties); squared distances are float64 of
the float64 coordinates.
"""

from __future__ import annotations

import numba
import numpy as np

from .grid_nn import UniformGrid, _insert, merge_rows as _merge_rows

# A skin lasts about this many steps of the motion measured when it is chosen (a forward list's
# skin, and the reverse and self lists' common one). Rebuilding a few rows costs only theirs
# (`RowLists`), so short lists rebuilt more often time better than long ones (30 and 12 before:
# beast under mesh_shared_thin.toml, runs side by side).
FORWARD_SKIN_STEPS = 12.0
SKIN_STEPS = 6.0
# A forward row that would outrun the widest margin within this many steps gets no list.
FAST_STEPS = 2.0
# Rebuild all reverse and self lists once more than this fraction of the vertices are outliers.
MAX_OUTLIER_FRACTION = 0.01
# Reach of the reverse and self lists beyond a row's k-th distance, in skins (more than 2 and 4:
# a vertex that is not an outlier moves up to 2 s, the self query too).
REVERSE_REACH, SELF_REACH = 2.5, 5.0
_SLACK = 1e-9  # relative; keeps a rounding of a radius from dropping a candidate
# Each list comes in bands of its build distances (row radius r plus these multiples of its
# skin; the lists reach 2, REVERSE_REACH and SELF_REACH skins), so a scan can stop at the
# first band out of reach. Any bands give the same answers; these timed well on spot runs.
_FORWARD_BANDS = np.array([0.5, 1.0, 1.5])
_REVERSE_BANDS = np.array([1.0, 2.0, 3.0])
_SELF_BANDS = np.array([1.0, 2.0, 3.0, 4.5, 6.0])


@numba.njit(nogil=True, cache=True)
def _scan(queries, points, starts, stops, cand, band_end, row_r, band_mult, unit, slack, extra, k, self_ids, bound2,
          out_idx, out_d2, ok):
    """k best of each query over its list and the `extra` points (all scanned); ok[q] = k-th <= bound2[q].

    Row q's list is cand[starts[q]:stops[q]] (a `RowLists` pool), in bands: its first band_end[q, b] entries were within
    row_r[q] + band_mult[b] * unit[q] of the query when the list was built (the bands of
    `UniformGrid.query_lists`, row_r its k-th distance then); slack[q] bounds how much
    nearer any entry not in `extra` can be now (the motion of query and entry since the build).
    The entries past band b are skipped once that radius less slack[q] exceeds the k-th best."""
    B = band_end.shape[1]
    skip_self = self_ids.shape[0] == queries.shape[0]
    for q in range(queries.shape[0]):
        p0, p1, p2 = queries[q, 0], queries[q, 1], queries[q, 2]
        me = self_ids[q] if skip_self else -1
        for s in range(k):
            out_d2[q, s] = np.inf
            out_idx[q, s] = -1
        n = 0
        b = 0
        for c in range(starts[q], stops[q]):
            while b < B and c == starts[q] + band_end[q, b]:  # band b (and any empty ones) done
                reach = row_r[q] + band_mult[b] * unit[q] - slack[q]
                if n == k and reach > 0 and reach * reach * (1.0 - 4 * _SLACK) > out_d2[q, k - 1]:
                    b = B + 1
                else:
                    b += 1
            if b > B:
                break  # every farther entry is out of reach
            j = cand[c]
            if j != me:
                d = (p0 - points[j, 0]) ** 2 + (p1 - points[j, 1]) ** 2 + (p2 - points[j, 2]) ** 2
                n = _insert(q, j, d, n, k, out_idx, out_d2)
        for e in range(extra.shape[0]):
            j = extra[e]
            if j == me:
                continue
            d = (p0 - points[j, 0]) ** 2 + (p1 - points[j, 1]) ** 2 + (p2 - points[j, 2]) ** 2
            if n == k and d > out_d2[q, k - 1]:
                continue  # not among the k best (the common case: tested before the duplicate test)
            seen = False  # an outlier may be in the list too
            for s in range(n):
                if out_idx[q, s] == j:
                    seen = True
            if not seen:
                n = _insert(q, j, d, n, k, out_idx, out_d2)
        ok[q] = n == k and out_d2[q, k - 1] <= bound2[q]


@numba.njit(nogil=True, cache=True)
def _compacted(buf, starts, stops):
    """The rows buf[starts[i]:stops[i]] packed one after the other: (buffer, new starts, new stops)."""
    n = starts.shape[0]
    new_starts = np.empty(n, np.int64)
    new_stops = np.empty(n, np.int64)
    total = 0
    for i in range(n):
        total += stops[i] - starts[i]
    out = np.empty(max(total, 16), np.int64)
    at = 0
    for i in range(n):
        new_starts[i] = at
        for c in range(starts[i], stops[i]):
            out[at] = buf[c]
            at += 1
        new_stops[i] = at
    return out, new_starts, new_stops


class RowLists:
    """Every row's candidate list in one buffer: row i's is ``buf[starts[i]:stops[i]]``.

    Built from CSR (offsets (N+1,), entries). `replace` appends the new lists of some rows at the
    end of the buffer, so rebuilding a few rows costs their entries, not every row's (as rewriting
    the CSR would: a step of a DDK run rebuilds a handful of its thousands of rows). The rows'
    old entries are left behind as garbage; once it outweighs the live entries the buffer is
    packed again (amortised over at least as many appended entries)."""

    def __init__(self, offsets: np.ndarray, entries: np.ndarray):
        self.buf = np.ascontiguousarray(entries, dtype=np.int64)
        self.starts = np.ascontiguousarray(offsets[:-1], dtype=np.int64).copy()
        self.stops = np.ascontiguousarray(offsets[1:], dtype=np.int64).copy()
        self.used = self.live = len(entries)

    def replace(self, rows: np.ndarray, offsets: np.ndarray, entries: np.ndarray) -> None:
        """Row rows[r]'s list becomes entries[offsets[r]:offsets[r+1]] (rows distinct)."""
        old = int((self.stops[rows] - self.starts[rows]).sum())
        end = self.used + len(entries)
        if end > len(self.buf):
            grown = np.empty(max(2 * len(self.buf), end, 16), np.int64)
            grown[:self.used] = self.buf[:self.used]
            self.buf = grown
        self.buf[self.used:end] = entries
        self.starts[rows] = self.used + offsets[:-1]
        self.stops[rows] = self.used + offsets[1:]
        self.used, self.live = end, self.live + len(entries) - old
        if self.used > 2 * self.live + 4096:
            self.buf, self.starts, self.stops = _compacted(self.buf, self.starts, self.stops)
            self.used = self.live

    def row(self, i: int) -> np.ndarray:
        """Row i's list (a view)."""
        return self.buf[self.starts[i]:self.stops[i]]


def _sq_moved(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = a - b
    return np.einsum("ij,ij->i", d, d)


def _level_for(levels: list[UniformGrid], radii: np.ndarray, cells_per_radius: float) -> np.ndarray:
    """Per row, the finest grid whose cells are at least radius / cells_per_radius (the coarsest
    when none is)."""
    sides = np.array([g.cell for g in levels])
    return np.minimum(np.searchsorted(sides * cells_per_radius, radii), len(levels) - 1)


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
        # wide enough to last some steps at the vertex's speed, narrow enough to keep lists short
        skin = np.clip(FORWARD_SKIN_STEPS * speed[rows], self.min_skin, self.max_skin)
        # A row faster than the widest margin lasts gets no list (margin 0: searched again at its
        # next step): far from a small target, as when a sphere first shrinks into a ball inside
        # it, a list holds hundreds of points and is stale a step later.
        fast = speed[rows] * FAST_STEPS > self.max_skin
        skin[fast], level[fast] = 0.0, -1
        r = np.empty(len(rows))
        off, cand = np.zeros(len(rows) + 1, np.int64), np.zeros(0, np.int64)
        band_end = np.zeros((len(rows), len(_FORWARD_BANDS)), np.int64)
        for lv in np.unique(level):
            sub = np.flatnonzero(level == lv)
            if lv < 0:  # the nearest target alone, from the KD-tree
                _, nearest = self.levels[0].tree.query(q[sub])
                c = np.ascontiguousarray(nearest, dtype=np.int64)
                o = np.arange(len(sub) + 1, dtype=np.int64)
                d2 = _sq_moved(q[sub], self.targets[c])[:, None]
                ends = np.ones((len(sub), len(_FORWARD_BANDS)), np.int64)
            else:
                _, d2, o, c, ends = self.levels[lv].query_lists(q[sub], 1, 2 * skin[sub] * (1 + _SLACK),
                                                                _FORWARD_BANDS, skin[sub])
            r[sub] = np.sqrt(d2[:, 0])
            if len(sub) == len(rows):
                off, cand = o, c
            else:
                off, cand = _merge_rows(off, cand, sub, o, c)
            band_end[sub] = ends
        if self.x0 is None:
            self.x0, self.skin, self.r, self.lists, self.band_end = x.copy(), skin, r, RowLists(off, cand), band_end
        else:
            self.x0[rows], self.skin[rows], self.r[rows], self.band_end[rows] = q, skin, r, band_end
            self.lists.replace(rows, off, cand)
        self.rows_built += len(rows)

    def query(self, x: np.ndarray, speed: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """x (V, 3) float64 -> idx (V,) int64, d2 (V,) float64 of the nearest target.

        speed: (V,) how far each point moved in the last step (sizes the skins of rebuilt lists)."""
        speed = np.zeros(len(x)) if speed is None else speed
        if self.x0 is None or self.x0.shape != x.shape:
            self.x0, self.last_d2 = None, None
            self._build(x, np.arange(len(x)), speed)
            moved2 = np.zeros(len(x))
        else:
            moved2 = _sq_moved(x, self.x0)
            stale = np.flatnonzero(moved2 > self.skin**2)
            if len(stale):
                self._build(x, stale, speed)
                moved2[stale] = 0.0  # rebuilt where they are
        idx = np.empty((len(x), 1), np.int64)
        d2 = np.empty((len(x), 1))
        ok = np.empty(len(x), np.bool_)
        moved = np.sqrt(moved2)  # the targets are fixed: an entry is at most this much nearer than when listed
        lists = self.lists
        _scan(x, self.targets, lists.starts, lists.stops, lists.buf, self.band_end, self.r, _FORWARD_BANDS, self.skin, moved,
              np.zeros(0, np.int64), 1, np.zeros(0, np.int64), np.full(len(x), np.inf), idx, d2, ok)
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
        _, d2, off, cand, self.rev_band_end = self._search(x, self.y, None)
        self.rev_lists = RowLists(off, cand)
        self.rev_r = np.sqrt(d2[:, -1])
        if self.k:
            _, d2, off, cand, self.self_band_end = self._search(x, x, np.arange(len(x)))
            self.self_lists = RowLists(off, cand)
            self.self_r = np.sqrt(d2[:, -1])
            self.self_at = x.copy()  # where each self row's list was built
        self.rev_moved_then = np.zeros(len(self.y))  # the farthest non-outlier from x0 when a row was built
        self.self_moved_then = np.zeros(len(x))
        self.ever_out = np.zeros(len(x), np.bool_)
        self.outliers = np.zeros(0, np.int64)
        self.moved_max = 0.0  # now: the farthest any vertex that is not an outlier is from x0
        self.resets += 1

    def refresh(self, x: np.ndarray, speed: np.ndarray | None = None) -> None:
        """Take the cloud's new positions x (V, 3) float64; speed (V,): last step's motion."""
        self._grid_now = None
        speed = np.zeros(len(x)) if speed is None else speed
        if self.x0 is None or self.x0.shape != x.shape:
            self._reset(x, speed)
            return
        # An outlier stays one until the next reset: a list built while a vertex was away from x0
        # may miss it, so only a vertex that never left its skin is bounded by the lists.
        moved2 = _sq_moved(x, self.x0)
        self.ever_out |= moved2 > self.s**2
        self.outliers = np.flatnonzero(self.ever_out)
        if len(self.outliers) > max(8, MAX_OUTLIER_FRACTION * len(x)):
            self._reset(x, speed)
        else:
            self.moved_max = float(np.sqrt(np.max(moved2, where=~self.ever_out, initial=0.0)))

    def _search(self, x: np.ndarray, queries: np.ndarray, self_ids: np.ndarray | None):
        """Fresh answers and lists (`UniformGrid.query_lists`: idx, d2, offsets, entries, band_end)
        of reverse rows (self_ids None) or of the self rows of vertices self_ids (queries = x[self_ids])."""
        n = len(queries)
        if self_ids is None:
            return self._grid(x).query_lists(queries, 1, np.full(n, REVERSE_REACH * self.s * (1 + _SLACK)),
                                             _REVERSE_BANDS, np.full(n, self.s))
        return self._grid(x).query_lists(queries, self.k, np.full(n, SELF_REACH * self.s * (1 + _SLACK)), _SELF_BANDS,
                                         np.full(n, self.s), skip_self=True, self_ids=self_ids)

    def _rebuild(self, x: np.ndarray, rows: np.ndarray, queries: np.ndarray,
                 reverse: bool) -> tuple[np.ndarray, np.ndarray]:
        """Fresh answers (idx, d2) of `rows` and new lists for them."""
        if reverse:
            i, d2, off, cand, band_end = self._search(x, queries, None)
            self.rev_r[rows], self.rev_band_end[rows] = np.sqrt(d2[:, -1]), band_end
            self.rev_moved_then[rows] = self.moved_max
            self.rev_lists.replace(rows, off, cand)
        else:
            i, d2, off, cand, band_end = self._search(x, queries, rows)
            self.self_r[rows], self.self_band_end[rows] = np.sqrt(d2[:, -1]), band_end
            self.self_at[rows], self.self_moved_then[rows] = queries, self.moved_max
            self.self_lists.replace(rows, off, cand)
        self.rows_built += len(rows)
        return i, d2

    def reverse(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest point of x (after `refresh(x)`) of every y: idx (M,) int64, d2 (M,) float64."""
        M = len(self.y)
        idx = np.empty((M, 1), np.int64)
        d2 = np.empty((M, 1))
        ok = np.empty(M, np.bool_)
        # A vertex that is not an outlier moved at most slack since a row's list was built (its
        # distance from x0 then plus now), so one not in the list is beyond r + REVERSE_REACH s - slack.
        slack = self.rev_moved_then + self.moved_max
        bound2 = ((self.rev_r + REVERSE_REACH * self.s - slack) * (1 - _SLACK)) ** 2
        lists = self.rev_lists
        _scan(self.y, x, lists.starts, lists.stops, lists.buf, self.rev_band_end, self.rev_r, _REVERSE_BANDS, np.full(M, self.s),
              slack, self.outliers, 1, np.zeros(0, np.int64), bound2, idx, d2, ok)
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
        # as in `reverse`, plus the query's own motion since its list was built (at most 2 s)
        slack = np.sqrt(_sq_moved(x, self.self_at)) + self.self_moved_then + self.moved_max
        bound2 = ((self.self_r + SELF_REACH * self.s - slack) * (1 - _SLACK)) ** 2
        lists = self.self_lists
        _scan(x, x, lists.starts, lists.stops, lists.buf, self.self_band_end, self.self_r, _SELF_BANDS, np.full(V, self.s),
              slack, self.outliers, k, np.arange(V, dtype=np.int64), bound2, idx, d2, ok)
        ok[self.outliers] = False  # an outlier's own list was built where it no longer is
        bad = np.flatnonzero(~ok)
        if len(bad):
            idx[bad], d2[bad] = self._rebuild(x, bad, x[bad], reverse=False)
        return idx, d2
