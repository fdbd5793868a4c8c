"""Exact k nearest neighbours on a uniform grid, compiled (numba), for points near a surface.

A DDK step asks three neighbour questions about shapes that, after the first steps, lie close
to each other: the nearest target point of every vertex, the nearest vertex of every target
point, and the k nearest other vertices of every vertex (the potential). scipy's cKDTree spends
1.5-3 us per query on them (plus a tree over x every step); a grid of cells a few point
spacings wide (the DDK uses 3) answers most of them from the 27 cells around the query.

A query visits rings of cells around its own cell (ring r: the cells at Chebyshev distance r).
Any point not yet seen after ring r lies at least ``r * cell`` away, so the search stops as soon
as its k-th best distance is within that radius; the answer is exact. A query that still has no
certain answer after ``max_ring`` rings (far from every point: the first steps of a sphere
shrinking onto its target) is reported unresolved, and the caller answers it with a KD-tree.

`UniformGrid.query_lists` also lists, in the same search, every point within the k-th distance
plus a reach (the search goes on until no unseen point can be that near): the Verlet lists of
:mod:`.verlet` cost one search per row instead of a search and a ball query.
"""

from __future__ import annotations

import numba
import numpy as np
from scipy.spatial import cKDTree

_MAX_CELLS = 1 << 21  # a grid of at most ~2M cells (16 MiB of offsets); coarser cells beyond
_MARGIN = 1e-9  # relative: keeps a rounding of the ring radius from stopping a search early


def median_spacing(points: np.ndarray, tree: cKDTree | None = None) -> float:
    """Median distance (units of points) from a point of points (N, 3) to its nearest other point;
    tree: a cKDTree over those points, if one is at hand."""
    if len(points) < 2:
        return 1.0
    dist, _ = (tree if tree is not None else cKDTree(points)).query(points, k=2)
    return float(np.median(dist[:, 1])) or 1.0


@numba.njit(nogil=True, cache=True)
def _build(points, origin, cell, dims):
    n = points.shape[0]
    nx, ny, nz = dims[0], dims[1], dims[2]
    key = np.empty(n, np.int64)
    counts = np.zeros(nx * ny * nz + 1, np.int64)
    for i in range(n):
        ix = min(max(int(np.floor((points[i, 0] - origin[0]) / cell)), 0), nx - 1)
        iy = min(max(int(np.floor((points[i, 1] - origin[1]) / cell)), 0), ny - 1)
        iz = min(max(int(np.floor((points[i, 2] - origin[2]) / cell)), 0), nz - 1)
        key[i] = (ix * ny + iy) * nz + iz
        counts[key[i] + 1] += 1
    for c in range(nx * ny * nz):
        counts[c + 1] += counts[c]
    order = np.empty(n, np.int64)
    fill = counts[:-1].copy()
    for i in range(n):
        order[fill[key[i]]] = i
        fill[key[i]] += 1
    return counts, order


@numba.njit(nogil=True, cache=True, inline="always")
def _insert(q, j, d, n, k, out_idx, out_d2):
    """Offer point j at squared distance d to row q's sorted k best (n filled); returns the new n."""
    last = k - 1
    if n == k and (d > out_d2[q, last] or (d == out_d2[q, last] and j >= out_idx[q, last])):
        return n
    pos = n if n < k else last
    while pos > 0 and (out_d2[q, pos - 1] > d or (out_d2[q, pos - 1] == d and out_idx[q, pos - 1] > j)):
        out_d2[q, pos] = out_d2[q, pos - 1]
        out_idx[q, pos] = out_idx[q, pos - 1]
        pos -= 1
    out_d2[q, pos] = d
    out_idx[q, pos] = j
    return n + 1 if n < k else n


@numba.njit(nogil=True, cache=True, inline="always")
def _reach(p0, p1, p2, c0, c1, c2, r, origin, cell, dims):
    """How far a query lies from the outside of the block of cells within ring r of its cell c:
    every unseen point is at least that far (sides at the grid's edge have nothing beyond)."""
    reach = np.inf
    if c0 - r > 0:
        reach = min(reach, p0 - (origin[0] + (c0 - r) * cell))
    if c0 + r + 1 < dims[0]:
        reach = min(reach, origin[0] + (c0 + r + 1) * cell - p0)
    if c1 - r > 0:
        reach = min(reach, p1 - (origin[1] + (c1 - r) * cell))
    if c1 + r + 1 < dims[1]:
        reach = min(reach, origin[1] + (c1 + r + 1) * cell - p1)
    if c2 - r > 0:
        reach = min(reach, p2 - (origin[2] + (c2 - r) * cell))
    if c2 + r + 1 < dims[2]:
        reach = min(reach, origin[2] + (c2 + r + 1) * cell - p2)
    return reach


@numba.njit(nogil=True, cache=True)
def _query(points, starts, order, origin, cell, dims, queries, k, self_ids, max_ring, add, band_mult, unit,
                 out_idx, out_d2, unresolved):
    """The k nearest points of every query (into out_idx, out_d2) and, in the same search, its
    list: its points within r_q + add[q] (r_q its k-th distance), in bands of radius
    r_q + band_mult[b] * unit[q] as `_within` orders its bands (add 0: the k nearest and any ties).
    A query the rings cannot settle (or that meets more than 4,096 points) is marked unresolved
    and its row left empty."""
    Q = queries.shape[0]
    skip_self = self_ids.shape[0] == Q
    B = band_mult.shape[0]
    offsets = np.zeros(Q + 1, np.int64)
    band_end = np.zeros((Q, B), np.int64)
    cand = np.empty(16 * Q, np.int64)
    seen_j = np.empty(4096, np.int64)
    seen_d = np.empty(4096, np.float64)
    row_b = np.empty(4096, np.int64)
    counts = np.zeros(B + 1, np.int64)
    at = 0
    for q in range(Q):
        p0, p1, p2 = queries[q, 0], queries[q, 1], queries[q, 2]
        extra = add[q]
        c0 = min(max(int(np.floor((p0 - origin[0]) / cell)), 0), dims[0] - 1)
        c1 = min(max(int(np.floor((p1 - origin[1]) / cell)), 0), dims[1] - 1)
        c2 = min(max(int(np.floor((p2 - origin[2]) / cell)), 0), dims[2] - 1)
        for s in range(k):
            out_d2[q, s] = np.inf
            out_idx[q, s] = -1
        n = 0
        n_seen = 0
        limit2 = np.inf
        done = False
        for r in range(max_ring + 1):
            for i0 in range(max(c0 - r, 0), min(c0 + r, dims[0] - 1) + 1):
                e0 = abs(i0 - c0) == r
                lo = origin[0] + i0 * cell
                g0 = max(lo - p0, 0.0, p0 - lo - cell)
                for i1 in range(max(c1 - r, 0), min(c1 + r, dims[1] - 1) + 1):
                    e1 = e0 or abs(i1 - c1) == r
                    lo = origin[1] + i1 * cell
                    g1 = max(lo - p1, 0.0, p1 - lo - cell)
                    if e1:
                        z, z_hi, z_step = max(c2 - r, 0), min(c2 + r, dims[2] - 1), 1
                    else:  # inside the shell only the two z faces are new
                        z, z_hi, z_step = c2 - r, c2 + r, max(2 * r, 1)
                    while z <= z_hi:
                        c = (i0 * dims[1] + i1) * dims[2] + z
                        if 0 <= z < dims[2] and starts[c] < starts[c + 1]:
                            lo = origin[2] + z * cell
                            g2 = max(lo - p2, 0.0, p2 - lo - cell)
                            # cells and points beyond the k-th best plus the list's reach are skipped
                            if g0 * g0 + g1 * g1 + g2 * g2 <= limit2:
                                for t in range(starts[c], starts[c + 1]):
                                    j = order[t]
                                    if skip_self and j == self_ids[q]:
                                        continue
                                    d = (p0 - points[t, 0]) ** 2 + (p1 - points[t, 1]) ** 2 + (p2 - points[t, 2]) ** 2
                                    if d <= limit2:
                                        n = _insert(q, j, d, n, k, out_idx, out_d2)
                                        if n_seen < seen_j.shape[0]:
                                            seen_j[n_seen] = j
                                            seen_d[n_seen] = d
                                        n_seen += 1
                                        if n == k:
                                            limit2 = ((np.sqrt(out_d2[q, k - 1]) + extra) * (1.0 + _MARGIN)) ** 2
                        z += z_step
            reach = _reach(p0, p1, p2, c0, c1, c2, r, origin, cell, dims)
            if reach == np.inf or (n == k and limit2 <= (reach * (1.0 - _MARGIN)) ** 2):
                done = n == k
                break
        unresolved[q] = not done or n_seen > seen_j.shape[0]
        nb = 0
        if not unresolved[q]:  # every point within r_q + add was examined: keep those, banded
            kth = np.sqrt(out_d2[q, k - 1])
            for e in range(n_seen):
                if seen_d[e] <= limit2:
                    seen_j[nb] = seen_j[e]
                    row_b[nb] = _band_index(seen_d[e], kth, band_mult, unit[q])
                    nb += 1
        cand = _append_row(cand, at, seen_j, row_b, nb, band_end, q, counts)
        at += nb
        offsets[q + 1] = at
    return offsets, cand[:at].copy(), band_end


@numba.njit(nogil=True, cache=True)
def _within(points, starts, order, origin, cell, dims, queries, radii, band_base, band_mult, band_unit, capacity):
    """The points within radii[i] of every query i, in one pass: CSR offsets (Q+1,) and entries.

    Bands of radius band_base[i] + band_mult[b] * band_unit[i] (band_mult (B,) ascending, or
    empty): each row's entries come band by band (band 0 first, ..., then the rest), and
    band_end[i, b] (Q, B) counts the row's entries within band b. capacity: a guess at the
    total count (the buffers grow as needed)."""
    Q = queries.shape[0]
    B = band_mult.shape[0]
    offsets = np.zeros(Q + 1, np.int64)
    band_end = np.zeros((Q, B), np.int64)
    cand = np.empty(max(capacity, 16), np.int64)
    row_j = np.empty(64, np.int64)  # the row's entries and their bands, before the counting sort
    row_b = np.empty(64, np.int64)
    counts = np.zeros(B + 1, np.int64)
    at = 0
    for q in range(Q):
        R = radii[q]
        R2 = R * R
        p0, p1, p2 = queries[q, 0], queries[q, 1], queries[q, 2]
        lo0 = max(int(np.floor((p0 - R - origin[0]) / cell)), 0)
        hi0 = min(int(np.floor((p0 + R - origin[0]) / cell)), dims[0] - 1)
        lo1 = max(int(np.floor((p1 - R - origin[1]) / cell)), 0)
        hi1 = min(int(np.floor((p1 + R - origin[1]) / cell)), dims[1] - 1)
        lo2 = max(int(np.floor((p2 - R - origin[2]) / cell)), 0)
        hi2 = min(int(np.floor((p2 + R - origin[2]) / cell)), dims[2] - 1)
        n = 0
        for i0 in range(lo0, hi0 + 1):
            lo = origin[0] + i0 * cell
            g0 = max(lo - p0, 0.0, p0 - lo - cell)
            for i1 in range(lo1, hi1 + 1):
                lo = origin[1] + i1 * cell
                g1 = max(lo - p1, 0.0, p1 - lo - cell)
                base = (i0 * dims[1] + i1) * dims[2]
                for i2 in range(lo2, hi2 + 1):
                    c = base + i2
                    if starts[c] == starts[c + 1]:
                        continue
                    lo = origin[2] + i2 * cell
                    g2 = max(lo - p2, 0.0, p2 - lo - cell)
                    if g0 * g0 + g1 * g1 + g2 * g2 > R2:
                        continue
                    for t in range(starts[c], starts[c + 1]):
                        d = (p0 - points[t, 0]) ** 2 + (p1 - points[t, 1]) ** 2 + (p2 - points[t, 2]) ** 2
                        if d > R2:
                            continue
                        if n == row_j.shape[0]:
                            row_j = _grown(row_j, n)
                            row_b = _grown(row_b, n)
                        row_j[n] = order[t]
                        row_b[n] = _band_index(d, band_base[q], band_mult, band_unit[q])
                        n += 1
        cand = _append_row(cand, at, row_j, row_b, n, band_end, q, counts)
        at += n
        offsets[q + 1] = at
    return offsets, cand[:at].copy(), band_end


@numba.njit(nogil=True, cache=True, inline="always")
def _band_index(d2, base, band_mult, unit):
    """The first band whose radius base + band_mult[b] * unit covers squared distance d2 (B when
    none does)."""
    band = 0
    while band < band_mult.shape[0] and d2 > (base + band_mult[band] * unit) ** 2:
        band += 1
    return band


@numba.njit(nogil=True, cache=True, inline="always")
def _append_row(cand, at, entries, band_of, n, band_end, q, counts):
    """Write row q's n entries into cand from `at`, band by band (a counting sort on band_of),
    and their cumulative counts into band_end[q]; returns cand, grown if it had no room.
    counts: scratch of B + 1 ints."""
    while at + n > cand.shape[0]:
        cand = _grown(cand, at)
    counts[:] = 0
    for e in range(n):
        counts[band_of[e] + 1] += 1
    for b in range(band_end.shape[1]):
        counts[b + 1] += counts[b]
        band_end[q, b] = counts[b + 1]
    for e in range(n):
        cand[at + counts[band_of[e]]] = entries[e]
        counts[band_of[e]] += 1
    return cand


@numba.njit(nogil=True, cache=True)
def _grown(buffer, used):
    """buffer twice as long, its first `used` entries kept."""
    out = np.empty(2 * max(buffer.shape[0], 1), buffer.dtype)
    out[:used] = buffer[:used]
    return out


@numba.njit(nogil=True, cache=True)
def merge_rows(offsets, cand, rows, new_offsets, new_cand):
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


class UniformGrid:
    """A uniform grid over points (N, 3) float64 with cubic cells of side `cell` (units of points).

    tree: a cKDTree over the same points for the queries the grid cannot settle (built on first
    need when not given; several grids over one cloud can share one).
    """

    def __init__(self, points: np.ndarray, cell: float, tree: cKDTree | None = None):
        self.points = np.ascontiguousarray(points, dtype=np.float64)
        lo, hi = self.points.min(0), self.points.max(0)
        extent = np.maximum(hi - lo, 1e-12)
        cell = max(float(cell), float((np.prod(extent) / _MAX_CELLS) ** (1 / 3)), 1e-12)
        self.cell = cell
        self.origin = lo
        self.dims = np.maximum(np.ceil(extent / cell).astype(np.int64), 1)
        self.starts, self.order = _build(self.points, self.origin, cell, self.dims)
        self.sorted_points = np.ascontiguousarray(self.points[self.order])  # cell by cell: scans read memory in order
        self._tree = tree

    @property
    def tree(self) -> cKDTree:
        """A KD-tree over the grid's points (built on first need, or the one given)."""
        if self._tree is None:
            self._tree = cKDTree(self.points, leafsize=64)
        return self._tree

    def query(self, queries: np.ndarray, k: int = 1, skip_self: bool = False,
              max_ring: int = 2, self_ids: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, int]:
        """The k nearest grid points of every query (Q, 3), nearest first.

        skip_self: the queries are the grid's own points, query i never returns point i (or
            point self_ids[i], when the queries are the points self_ids of the grid).
        Returns idx (Q, k) int64, d2 (Q, k) float64 squared distances, and how many queries a
        KD-tree had to answer (those farther than about max_ring cells from every point).
        """
        Q = len(queries)
        idx, d2, _, _, _, rows = self._search(queries, k, np.zeros(Q), np.zeros(0), np.zeros(Q), skip_self, self_ids,
                                              max_ring)
        return idx, d2, len(rows)

    def _search(self, queries, k, add, band_mult, unit, skip_self, self_ids, max_ring):
        """`_query` on this grid (add, band_mult, unit: float64 arrays), the queries it cannot
        settle answered by a KD-tree: idx, d2, offsets, entries, band_end, and those queries'
        rows (their lists left empty)."""
        queries = np.ascontiguousarray(queries, dtype=np.float64)
        Q = queries.shape[0]
        need = k + (1 if skip_self else 0)
        if need > len(self.points):
            raise ValueError(f"UniformGrid.query: k={k} but the grid holds {len(self.points)} points")
        idx = np.empty((Q, k), np.int64)
        d2 = np.empty((Q, k), np.float64)
        unresolved = np.empty(Q, np.bool_)
        if skip_self:
            self_ids = np.arange(Q, dtype=np.int64) if self_ids is None else np.ascontiguousarray(self_ids, dtype=np.int64)
        else:
            self_ids = np.zeros(0, np.int64)
        offsets, cand, band_end = _query(self.sorted_points, self.starts, self.order, self.origin, self.cell, self.dims,
                                         queries, k, self_ids, max_ring, add, band_mult, unit, idx, d2, unresolved)
        rows = np.flatnonzero(unresolved)
        if len(rows):
            dist, i = self.tree.query(queries[rows], k=need)
            dist, i = dist.reshape(len(rows), need), i.reshape(len(rows), need)
            if skip_self:
                keep = i != self_ids[rows][:, None]
                # drop the row's own index (or, with duplicates missing it, the farthest hit)
                drop_last = keep.all(1)
                keep[drop_last, -1] = False
                i = i[keep].reshape(len(rows), k)
                dist = dist[keep].reshape(len(rows), k)
            idx[rows] = i
            diff = queries[rows, None, :] - self.points[i]
            d2[rows] = (diff * diff).sum(-1)
        return idx, d2, offsets, cand, band_end, rows

    def query_lists(self, queries: np.ndarray, k: int, add: np.ndarray, band_mult: np.ndarray, unit: np.ndarray,
                    skip_self: bool = False,
                    self_ids: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """`query` and, in the same search, each query's list: the grid points within r_q + add[q]
        of it (r_q its k-th distance; with skip_self its own point left out), in bands of radius
        r_q + band_mult[b] * unit[q] as `within` gives them.

        Returns idx (Q, k), d2 (Q, k) as `query`, offsets (Q+1,), entries, band_end (Q, B)."""
        add = np.ascontiguousarray(add, dtype=np.float64)
        band_mult = np.ascontiguousarray(band_mult, dtype=np.float64)
        unit = np.ascontiguousarray(unit, dtype=np.float64)
        idx, d2, offsets, cand, band_end, rows = self._search(queries, k, add, band_mult, unit, skip_self, self_ids, 2)
        if len(rows):  # far queries, answered by the KD-tree: their lists from a ball query
            q = np.ascontiguousarray(queries, dtype=np.float64)[rows]
            r_rows = np.sqrt(d2[rows, -1])
            off, c, ends = self.within(q, (r_rows + add[rows]) * (1 + _MARGIN), (r_rows, band_mult, unit[rows]))
            offsets, cand = merge_rows(offsets, cand, rows, off, c)
            band_end[rows] = ends
        return idx, d2, offsets, cand, band_end

    def within(self, queries: np.ndarray, radii: np.ndarray,
               bands: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
               ) -> tuple[np.ndarray, np.ndarray] | tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The grid points within radii[i] of every query (Q, 3), as CSR (offsets (Q+1,), indices).

        bands: (base (Q,), mult (B,) ascending, unit (Q,)), band b of row i of radius
        base[i] + mult[b] * unit[i] (as `query_lists` bands); with it each row lists its points
        band by band (nearest band first) and a third array, band_end (Q, B), counts a row's
        points within each band's radius."""
        queries = np.ascontiguousarray(queries, dtype=np.float64)
        radii = np.ascontiguousarray(radii, dtype=np.float64)
        base, mult, unit = (np.zeros(len(queries)), np.zeros(0), np.zeros(len(queries))) if bands is None else bands
        offsets, cand, band_end = _within(self.sorted_points, self.starts, self.order, self.origin, self.cell,
                                          self.dims, queries, radii, np.ascontiguousarray(base, dtype=np.float64),
                                          np.ascontiguousarray(mult, dtype=np.float64),
                                          np.ascontiguousarray(unit, dtype=np.float64), 32 * len(queries))
        return (offsets, cand) if bands is None else (offsets, cand, band_end)
