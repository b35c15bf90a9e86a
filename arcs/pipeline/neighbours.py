"""Fixed-radius neighbours of points that lie along the drive.

A structure's overhead points lie along a narrow band of the drive: bucketed
by chainage (a counting sort, O(n)), the points within a radius of a query
lie in a few consecutive buckets.  That replaces a k-d tree over millions of
points (seconds to build) for the few hundred fixed-radius queries per lane
that the clearance fit makes.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["SweepIndex", "AlongIndex"]


@njit(cache=True)
def _bucket_sort(x, y, width):
    """Points ordered by bucket floor(x / width) (counting sort, stable:
    O(n) however the points come): (bucket start offsets, order, xs, ys,
    first bucket, width used); ``y`` may be empty (no ys)."""
    n = x.size
    lo = np.inf
    hi = -np.inf
    for i in range(n):
        if x[i] < lo:
            lo = x[i]
        if x[i] > hi:
            hi = x[i]
    if n == 0 or not (hi >= lo):
        lo = 0.0
        hi = 0.0
    # no more buckets than a few per point (a wide spread of x)
    width = max(width, (hi - lo) / (4.0 * n + 1024.0))
    b0 = np.floor(lo / width)
    nb = int(np.floor(hi / width) - b0) + 1
    key = np.empty(n, np.int32)
    starts = np.zeros(nb + 1, np.int64)
    for i in range(n):
        k = int(np.floor(x[i] / width) - b0) if x[i] == x[i] else nb - 1
        k = min(max(k, 0), nb - 1)
        key[i] = k
        starts[k + 1] += 1
    for k in range(nb):
        starts[k + 1] += starts[k]
    fill = starts[:-1].copy()
    order = np.empty(n, np.int32)          # a structure holds far fewer than 2**31 points
    for i in range(n):
        k = key[i]
        order[fill[k]] = i
        fill[k] += 1
    xs = np.empty(n)
    ys = np.empty(n if y.size == n else 0)
    for j in range(n):
        xs[j] = x[order[j]]
    if ys.size:
        for j in range(n):
            ys[j] = y[order[j]]
    return starts, order, xs, ys, b0, width


@njit(cache=True)
def _ball(starts, b0, width, xs, ys, order, qx, qy, r, fill, counts, out):
    """Points within distance r of each query (2-D, Euclidean): with
    ``fill`` False count them into ``counts``; with True write their
    indices into ``out`` (CSR by ``counts``), ascending per query."""
    nb = starts.size - 1
    r2 = r * r
    pos = 0
    for q in range(qx.size):
        x = qx[q]
        y = qy[q]
        if not (x == x and y == y):
            if not fill:
                counts[q] = 0
            continue
        k0 = int(max(np.floor((x - r) / width) - b0, 0.0))
        k1 = int(min(np.floor((x + r) / width) - b0, nb - 1.0))
        c = 0
        start = pos
        if k1 >= k0:
            for j in range(starts[k0], starts[k1 + 1]):
                dx = xs[j] - x
                dy = ys[j] - y
                if dx * dx + dy * dy <= r2:
                    if fill:
                        out[pos] = order[j]
                        pos += 1
                    c += 1
        if fill:
            out[start:pos] = np.sort(out[start:pos])
        else:
            counts[q] = c


class SweepIndex:
    """Fixed-radius neighbour queries over 2-D points bucketed along x.

    The subset of :class:`scipy.spatial.cKDTree` the clearance fits use
    (``query_ball_point`` with one radius), plus :meth:`query_csr`.  Built
    in O(n) (a counting sort into buckets ``width`` wide along x); a query
    costs the points in the buckets within ``r`` of it along x.

    Parameters
    ----------
    points : (n, 2) float64, or a pair (x, y) of (n,) arrays
        Already scaled as the queries will be (e.g. ``(sh / rs, v / rv)``).
    width : float
        Bucket width along x (the usual query radius).
    """

    def __init__(self, points, width: float = 1.0):
        if isinstance(points, tuple):
            x, y = (np.ascontiguousarray(a, float) for a in points)
        else:
            p = np.asarray(points, float)
            x, y = np.ascontiguousarray(p[:, 0]), np.ascontiguousarray(p[:, 1])
        self.n = x.size
        self.starts, self.order, self.xs, self.ys, self.b0, self.width = _bucket_sort(x, y, float(width))

    def query_csr(self, x, r: float):
        """(counts (Q,), indices): the neighbours of every query, query after
        query, each query's ascending."""
        x = np.asarray(x, float).reshape(-1, 2)
        qx = np.ascontiguousarray(x[:, 0])
        qy = np.ascontiguousarray(x[:, 1])
        counts = np.zeros(qx.size, np.int64)
        empty = np.zeros(0, np.int64)
        args = (self.starts, self.b0, self.width, self.xs, self.ys, self.order, qx, qy, float(r))
        _ball(*args, False, counts, empty)
        out = np.empty(int(counts.sum()), np.int64)
        _ball(*args, True, counts, out)
        return counts, out

    def query_ball_point(self, x, r: float, return_length: bool = False):
        """As :meth:`scipy.spatial.cKDTree.query_ball_point` for an (m, 2)
        array of queries and one radius: a list of index arrays, or their
        lengths."""
        counts, idx = self.query_csr(x, r)
        if return_length:
            return counts
        return np.split(idx, np.cumsum(counts)[:-1]) if counts.size else []


@njit(cache=True)
def _near_buckets(starts, b0, width, order, xs, centres, reach, out):
    """Indices (into the original points) of the points within ``reach``
    of any of the sorted ``centres``; returns their count."""
    nb = starts.size - 1
    n = 0
    last = -1                      # last bucket already taken (centres are sorted)
    for c in centres:
        k0 = int(max(np.floor((c - reach) / width) - b0, 0.0))
        k1 = int(min(np.floor((c + reach) / width) - b0, nb - 1.0))
        k0 = max(k0, last + 1)
        for k in range(k0, k1 + 1):
            for j in range(starts[k], starts[k + 1]):
                out[n] = j
                n += 1
        if k1 > last:
            last = k1
    # exact test on the bucketed candidates
    m = 0
    for t in range(n):
        j = out[t]
        x = xs[j]
        lo = np.searchsorted(centres, x)    # the nearest centres are lo - 1 and lo
        ok = False
        if lo < centres.size and abs(centres[lo] - x) <= reach:
            ok = True
        if lo > 0 and abs(centres[lo - 1] - x) <= reach:
            ok = True
        if ok:
            out[m] = order[j]
            m += 1
    return m


class AlongIndex:
    """Points bucketed along one coordinate (chainage), for "every point
    within ``reach`` of any of these places" without a pass over all of
    them: built once per structure and sensor in O(n), asked once per lane.

    Parameters
    ----------
    x : (n,) float64
    width : float
        Bucket width (the usual reach).
    """

    def __init__(self, x, width: float):
        x = np.ascontiguousarray(x, float)
        self.n = x.size
        self.starts, self.order, self.xs, _ys, self.b0, self.width = _bucket_sort(
            x, np.zeros(0), float(width))

    def near(self, centres, reach: float) -> np.ndarray:
        """Sorted indices of the points within ``reach`` of any centre."""
        c = np.sort(np.asarray(centres, float).reshape(-1))
        c = c[np.isfinite(c)]
        if c.size == 0 or self.n == 0:
            return np.zeros(0, np.int64)
        out = np.empty(self.n, np.int64)
        m = _near_buckets(self.starts, self.b0, self.width, self.order, self.xs, c, float(reach), out)
        return np.sort(out[:m])
