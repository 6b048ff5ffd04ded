"""Where closed polylines cross: a centerline that intersects itself, boundaries that fold
over (a width beyond the local radius) or touch each other (two parts of the corridor
overlapping).

Grid broad phase, then bounding boxes, then orientation tests: O(N + pairs) for polylines
of similar segment lengths, so a long straight costs O(N), not O(N^2).
"""
from __future__ import annotations

import numpy as np


def _candidate_pairs(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (a, b), a < b, of boxes [lo, hi] (N, 2) that share a cell of a uniform grid
    (cell ~ 2 x the median box size): every overlapping pair is among them, and a long
    straight (many boxes with the same x range) costs O(N), not O(N^2) as a sweep on x."""
    n = len(lo)
    base = lo.min(axis=0)
    size = np.max(hi - lo, axis=1)
    span = float(np.max(hi.max(axis=0) - base))
    cell = max(2.0 * float(np.median(size)), span / 4096.0, 1e-300)
    g0 = np.floor((lo - base) / cell).astype(np.int64)
    g1 = np.floor((hi - base) / cell).astype(np.int64)
    nxc, nyc = g1[:, 0] - g0[:, 0] + 1, g1[:, 1] - g0[:, 1] + 1
    cnt = nxc * nyc
    seg = np.repeat(np.arange(n), cnt)
    k = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    cx = g0[seg, 0] + k % nxc[seg]
    cy = g0[seg, 1] + k // nxc[seg]
    key = cx * (int(g1[:, 1].max()) + 1) + cy
    order = np.argsort(key, kind="stable")
    key, seg = key[order], seg[order]
    _, first, counts = np.unique(key, return_index=True, return_counts=True)
    group_end = np.repeat(first + counts, counts)
    later = group_end - np.arange(len(seg)) - 1           # partners after each entry in its cell
    ii = np.repeat(np.arange(len(seg)), later)
    if ii.size == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    jj = ii + 1 + (np.arange(ii.size) - np.repeat(np.cumsum(later) - later, later))
    a, b = seg[ii], seg[jj]
    a, b = np.minimum(a, b), np.maximum(a, b)
    pair = np.unique(a * n + b)
    pair = pair[(pair // n) != (pair % n)]
    return pair // n, pair % n


def _segment_crossings(p0: np.ndarray, p1: np.ndarray, skip) -> np.ndarray:
    """Pairs (i, j), i < j, of segments p0[k] -> p1[k] that cross properly.

    ``skip(i, j)`` -> bool mask of pairs to ignore (neighbours sharing an endpoint).
    Grid broad phase (``_candidate_pairs``), then bounding boxes, then orientation tests:
    O(N + pairs) for polylines of similar segment lengths.
    """
    lo = np.minimum(p0, p1)
    hi = np.maximum(p0, p1)
    a, b = _candidate_pairs(lo, hi)
    if a.size == 0:
        return np.zeros((0, 2), dtype=int)
    keep = ((lo[a, 0] <= hi[b, 0]) & (lo[b, 0] <= hi[a, 0])
            & (lo[a, 1] <= hi[b, 1]) & (lo[b, 1] <= hi[a, 1]))
    i, j = a[keep], b[keep]
    keep = ~skip(i, j)
    i, j = i[keep], j[keep]

    def orient(p, q, r):
        return (q[:, 0] - p[:, 0]) * (r[:, 1] - p[:, 1]) - (q[:, 1] - p[:, 1]) * (r[:, 0] - p[:, 0])

    o1 = orient(p0[i], p1[i], p0[j])
    o2 = orient(p0[i], p1[i], p1[j])
    o3 = orient(p0[j], p1[j], p0[i])
    o4 = orient(p0[j], p1[j], p1[i])
    hit = (o1 * o2 < 0) & (o3 * o4 < 0)
    pairs = np.column_stack([i[hit], j[hit]])
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))] if len(pairs) else pairs


def closed_polyline_crossings(xy: np.ndarray) -> np.ndarray:
    """Pairs (i, j) of crossing segments of the closed polyline xy (N, 2); segment k is xy[k] -> xy[k+1]."""
    n = len(xy)

    def skip(i, j):
        return (j - i <= 1) | ((i == 0) & (j == n - 1))

    return _segment_crossings(xy, np.roll(xy, -1, axis=0), skip)


def boundary_crossings(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Crossing segment pairs among the two closed boundary polylines (N, 2) each.

    Indices 0..N-1 are left segments, N..2N-1 right segments; a crossing within one
    boundary means it folds over (width > local radius), across them that they touch.
    """
    n = len(left)
    p0 = np.vstack([left, right])
    p1 = np.vstack([np.roll(left, -1, axis=0), np.roll(right, -1, axis=0)])

    def skip(i, j):
        same = (i < n) == (j < n)
        return same & ((j - i <= 1) | ((i % n == 0) & (j % n == n - 1)))

    return _segment_crossings(p0, p1, skip)


def boundary_folds(xy: np.ndarray, boundary: np.ndarray) -> np.ndarray:
    """Indices i where the boundary segment i -> i+1 runs against the centerline segment
    (a fold: the width on the inside of a turn exceeds the turn radius)."""
    db = np.roll(boundary, -1, axis=0) - boundary
    dc = np.roll(xy, -1, axis=0) - xy
    return np.flatnonzero(np.einsum("ij,ij->i", db, dc) <= 0.0)
