"""The lane model: the lane boundaries per profile cross-section.

Per cross-section along the drive, the lateral places of the lane
boundaries (left border first) and where each comes from (``SRC_*``: a
painted line, the scanned road's edge, the lane width, the road facts,
something beside the road).  Entry point: :class:`LaneModel` (which lane a
place lies in: :meth:`LaneModel.lane_of`, :meth:`LaneModel.lane_only`),
with the small robust helpers the lane stages share (``rolling_median``,
``group_median``).
"""

from __future__ import annotations

import warnings

import numpy as np
from numba import njit

__all__ = ["LaneModel", "SOURCE_NAMES", "rolling_median", "group_median"]


# where a lane boundary comes from (LaneModel.source)
SRC_NONE, SRC_LINE, SRC_EDGE, SRC_WIDTH, SRC_FACTS, SRC_WALL = 0, 1, 2, 3, 4, 5
SOURCE_NAMES = {SRC_LINE: "line", SRC_EDGE: "road_edge", SRC_WIDTH: "lane_width",
                SRC_FACTS: "road_facts", SRC_WALL: "beside_road"}


# The per-place helpers read one table, the cross-section chainages in
# column 0 and (for lanes) the boundaries after them: every array handed to
# a helper costs a reference-count increment and decrement per call.

@njit(cache=True, inline="always")
def _nearest_one(tab, x, guess):
    """Index of the cross-section chainage in ``tab[:, 0]`` (time order,
    mostly increasing) nearest to ``x``; of two equally near the lower.  The
    np.searchsorted position is walked to from ``guess`` (queries along
    the drive come nearly sorted), or searched when far."""
    n = tab.shape[0]
    if x != x:                             # NaN sorts last
        i = n
    else:
        i = min(max(guess, 0), n)
        steps = 0
        while i > 0 and tab[i - 1, 0] >= x and steps < 64:
            i -= 1
            steps += 1
        while i < n and tab[i, 0] < x and steps < 64:
            i += 1
            steps += 1
        if steps >= 64:                    # far: binary search (np.searchsorted, side='left')
            lo = 0
            hi = n
            while lo < hi:
                mid = (lo + hi) // 2
                if tab[mid, 0] < x:
                    lo = mid + 1
                else:
                    hi = mid
            i = lo
    pos = i
    i = min(max(i, 1), max(n - 1, 1))
    lo = min(max(i - 1, 0), n - 1)
    hi = min(max(i, 0), n - 1)
    return (hi if abs(tab[hi, 0] - x) < abs(tab[lo, 0] - x) else lo), pos


@njit(cache=True)
def _nearest_row(tab, q):
    """_nearest_one for every query."""
    out = np.empty(q.size, np.int64)
    g = 0
    for k in range(q.size):
        out[k], g = _nearest_one(tab, q[k], g)
    return out


@njit(cache=True, inline="always")
def _lane_at(tab, x, v, g):
    """Lane number at one place (see _lane_kernel), its cross-section and
    the next search start: (lane, row, g).  ``tab`` is LaneModel.table."""
    r, g = _nearest_one(tab, x, g)
    cnt = 0
    nb = 0
    for k in range(1, tab.shape[1]):
        b = tab[r, k]
        if b == b:
            nb += 1
            if b >= v:
                cnt += 1
    return (cnt if (cnt >= 1 and cnt <= nb - 1) else 0), r, g


@njit(cache=True)
def _lane_only_kernel(tab, sh, v):
    """_lane_kernel's lane numbers only (int8; no border)."""
    lane = np.zeros(v.size, np.int8)
    g = 0
    for i in range(v.size):
        lane[i], _r, g = _lane_at(tab, sh[i], v[i], g)
    return lane


@njit(cache=True)
def _lane_kernel(tab, sh, v):
    """LaneModel.lane_of per place: in the nearest cross-section, the
    number of boundaries left of (>=) it, when it lies between the
    outermost two; and that section's left border."""
    lane = np.zeros(v.size, np.int64)
    left = np.empty(v.size)
    g = 0
    for i in range(v.size):
        lane[i], r, g = _lane_at(tab, sh[i], v[i], g)
        left[i] = tab[r, 1]
    return lane, left


class LaneModel:
    """Lane boundaries per cross-section.

    Attributes
    ----------
    sh : (n,) float64
        Chainage of each cross-section (profile scan), m.
    lines : (n, L) float64
        Lateral offsets (m, left +, path frame) of the painted lines alive
        at each cross-section, sorted left to right, NaN-padded.
    left, right : (n,) float64
        Left and right road borders (m, path frame): the outermost lines,
        or the road edge where no edge line is painted.
    bounds : (n, L + 2) float64
        Boundaries used for lanes: left border, separators, right border.
    """

    def __init__(self, sh, bounds, lines, left_edge, right_edge):
        self.sh = sh
        self.bounds = bounds
        self.lines = lines
        self.left_edge = left_edge
        self.right_edge = right_edge
        # where each boundary comes from (SRC_*): a painted line, the seen
        # road's edge, the lane width from a line (never seen), the road facts
        self.source = np.where(np.isfinite(bounds), SRC_LINE, SRC_NONE).astype(np.int8)
        self.d = np.zeros(sh.shape)

    @property
    def inferred(self):
        """Boundaries never seen: placed at the lane width or from the road facts."""
        return (self.source == SRC_WIDTH) | (self.source == SRC_FACTS)

    @inferred.setter
    def inferred(self, value):
        value = np.asarray(value, bool)
        self.source = np.where(value, SRC_WIDTH, np.where(np.isfinite(self.bounds), SRC_LINE, SRC_NONE)
                               ).astype(np.int8)

    @property
    def n_lanes(self):
        return np.maximum(np.sum(np.isfinite(self.bounds), axis=1) - 1, 0)

    def row(self, sh):
        """Index of the cross-section nearest to chainages ``sh``."""
        sh = np.asarray(sh, float)
        return _nearest_row(np.ascontiguousarray(self.sh, float).reshape(-1, 1),
                            np.ascontiguousarray(sh).reshape(-1)).reshape(sh.shape)

    def lane_of(self, sh, v):
        """Lane number (1 = leftmost) of places (sh, v); 0 outside the road.

        Returns
        -------
        lane : (N,) int
        left : (N,) float64  lateral of the left border at sh (m)
        """
        if self.sh.size == 0:
            return np.zeros(np.shape(v), int), np.full(np.shape(v), np.nan)
        sh = np.asarray(sh, float)
        v = np.asarray(v)
        shape = np.broadcast(sh, v).shape
        vv = np.broadcast_to(v, shape)
        vv = np.ascontiguousarray(vv if vv.dtype in (np.float32, np.float64) else vv.astype(float))
        lane, left = _lane_kernel(self.table(),
                                  np.ascontiguousarray(np.broadcast_to(sh, shape), float).reshape(-1),
                                  vv.reshape(-1))
        return lane.reshape(shape), left.reshape(shape)

    def lane_only(self, sh, v):
        """:meth:`lane_of` without the left border: lane numbers (N,) int8
        (what a pass over millions of points needs, at an eighth of the memory)."""
        sh = np.ascontiguousarray(sh, float).reshape(-1)
        v = np.asarray(v).reshape(-1)
        if self.sh.size == 0:
            return np.zeros(v.shape, np.int8)
        v = np.ascontiguousarray(v if v.dtype in (np.float32, np.float64) else v.astype(float))
        return _lane_only_kernel(self.table(), sh, v)

    def table(self):
        """Cross-section chainages and boundaries side by side, (n, 1 + L + 2)
        (what the compiled lookups read; built once)."""
        t = getattr(self, "_table", None)
        if t is None or t.shape[0] != self.sh.size:
            t = self._table = np.ascontiguousarray(np.c_[np.asarray(self.sh, float).reshape(-1, 1),
                                                         np.asarray(self.bounds, float)])
        return t

    def offsets(self):
        """Boundaries as offsets from the left border (m, rightwards +)."""
        return self.bounds[:, :1] - self.bounds


def rolling_median(x, k: int):
    """Centred running median over ``k`` (odd) neighbours, NaN ignored, NaN
    where a window holds none (pandas' ``rolling(k, center=True,
    min_periods=1).median()``), without pandas (its import alone costs a
    quarter of a second of start-up)."""
    x = np.asarray(x, float)
    if x.size == 0:
        return x.copy()
    h = k // 2
    w = np.lib.stride_tricks.sliding_window_view(np.pad(x, (h, k - 1 - h), constant_values=np.nan), k)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmedian(w, axis=1)


def group_median(vals, keys):
    """Median of ``vals`` per distinct key, NaN ignored (NaN for a key with
    none): (sorted distinct keys, medians), as pandas' groupby().median()."""
    vals = np.asarray(vals, float)
    keys = np.asarray(keys)
    if vals.size == 0:
        return keys[:0], vals[:0]
    o = np.lexsort((vals, keys))            # by key, values ascending, NaN last
    k_s, v_s = keys[o], vals[o]
    first = np.flatnonzero(np.r_[True, k_s[1:] != k_s[:-1]])
    n_ok = np.add.reduceat(np.isfinite(v_s).astype(np.int64), first)
    lo = first + np.maximum(n_ok - 1, 0) // 2
    hi = first + np.maximum(n_ok, 1) // 2
    med = np.where(n_ok > 0, 0.5 * (v_s[lo] + v_s[hi]), np.nan)
    # odd counts: lo == hi (the middle value itself, not a sum halved)
    med = np.where((n_ok % 2) == 1, v_s[lo], med)
    return k_s[first], med


def _nanmax_rows(a):
    """Row-wise max ignoring NaN; NaN for an all-NaN row (no warning)."""
    ok = np.isfinite(a)
    out = np.max(np.where(ok, a, -np.inf), axis=1)
    return np.where(ok.any(axis=1), out, np.nan)
