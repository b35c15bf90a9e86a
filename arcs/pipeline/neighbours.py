"""Fixed-radius neighbours of points that lie along the drive.

A structure's overhead points come in time order, so they are already
nearly sorted by chainage: sorting them by it costs almost nothing, and the
points within a radius of a query lie in one run of that order.  That
replaces a k-d tree over millions of points (seconds to build) for the
few hundred fixed-radius queries per lane that the clearance fit makes.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["SweepIndex"]


@njit(cache=True)
def _ball(xs, ys, order, qx, qy, r, fill, counts, out):
    """Points within distance r of each query (2-D, Euclidean): with
    ``fill`` False count them into ``counts``; with True write their
    indices into ``out`` (CSR by ``counts``), ascending per query."""
    n = xs.size
    r2 = r * r
    pos = 0
    for q in range(qx.size):
        x = qx[q]
        y = qy[q]
        if not (x == x and y == y):
            if not fill:
                counts[q] = 0
            continue
        lo = np.searchsorted(xs, x - r, side="left")
        hi = np.searchsorted(xs, x + r, side="right")
        c = 0
        start = pos
        for k in range(lo, min(hi, n)):
            dx = xs[k] - x
            dy = ys[k] - y
            if dx * dx + dy * dy <= r2:
                if fill:
                    out[pos] = order[k]
                    pos += 1
                c += 1
        if fill:
            out[start:pos] = np.sort(out[start:pos])
        else:
            counts[q] = c


class SweepIndex:
    """Fixed-radius neighbour queries over 2-D points sorted along x.

    The subset of :class:`scipy.spatial.cKDTree` the clearance fits use
    (``query_ball_point`` with one radius), plus :meth:`query_csr`.  Built
    in O(n) on nearly sorted x (a stable sort); a query costs the points
    within ``r`` of it along x.

    Parameters
    ----------
    points : (n, 2) float64
        Already scaled as the queries will be (e.g. ``(sh / rs, v / rv)``).
    """

    def __init__(self, points):
        p = np.asarray(points, float)
        self.n = p.shape[0]
        self.order = np.argsort(p[:, 0], kind="stable").astype(np.int64)
        self.xs = np.ascontiguousarray(p[self.order, 0])
        self.ys = np.ascontiguousarray(p[self.order, 1])

    def query_csr(self, x, r: float):
        """(counts (Q,), indices): the neighbours of every query, query after
        query, each query's ascending."""
        x = np.asarray(x, float).reshape(-1, 2)
        qx = np.ascontiguousarray(x[:, 0])
        qy = np.ascontiguousarray(x[:, 1])
        counts = np.zeros(qx.size, np.int64)
        empty = np.zeros(0, np.int64)
        _ball(self.xs, self.ys, self.order, qx, qy, float(r), False, counts, empty)
        out = np.empty(int(counts.sum()), np.int64)
        _ball(self.xs, self.ys, self.order, qx, qy, float(r), True, counts, out)
        return counts, out

    def query_ball_point(self, x, r: float, return_length: bool = False):
        """As :meth:`scipy.spatial.cKDTree.query_ball_point` for an (m, 2)
        array of queries and one radius: a list of index arrays, or their
        lengths."""
        counts, idx = self.query_csr(x, r)
        if return_length:
            return counts
        return np.split(idx, np.cumsum(counts)[:-1]) if counts.size else []
