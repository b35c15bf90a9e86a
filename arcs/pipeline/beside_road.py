"""Things beside the road (a wall, kerb, guard rail, pier): a lane is
road, so none lies beyond them and none runs through them.

Entry points: :func:`_beside_road` (per profile scan, the innermost thing
beside the road on either side), :func:`persistent_beside` (what stands beside the road over
a length of the drive), :func:`drop_walled_lanes` and
:func:`clip_to_beside` (the lane model cut to it).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from arcs.pipeline.lane_model import SRC_LINE, SRC_WALL, LaneModel, rolling_median

__all__ = ["persistent_beside", "drop_walled_lanes", "clip_to_beside"]


@njit(cache=True)
def _walled_kernel(B, src, ol, orr, keep_m, min_lane_m):
    """drop_walled_lanes per cross-section (in place); lanes dropped per row."""
    n, L = B.shape
    dropped = np.zeros(n, np.int64)
    for r in range(n):
        nb = 0
        while nb < L and B[r, nb] == B[r, nb]:
            nb += 1
        if nb < 2:
            continue
        lo = 0
        hi = nb - 1
        w = ol[r]
        if w == w:
            while lo + 1 < hi and B[r, lo] > w - keep_m and min(B[r, lo], w) - B[r, lo + 1] < min_lane_m:
                lo += 1
        w = orr[r]
        if w == w:
            while hi - 1 > lo and B[r, hi] < w + keep_m and B[r, hi - 1] - max(B[r, hi], w) < min_lane_m:
                hi -= 1
        if not (B[r, lo] > 0.0 and B[r, hi] < 0.0):
            continue                           # never the lane the vehicle drives in
        # an outer boundary not painted (the seen road's end, the lane
        # width) beyond the thing beside the road: the road ends there
        w = ol[r]
        if w == w and B[r, lo] > w and src[r, lo] != 1 and w > B[r, lo + 1] + min_lane_m:
            B[r, lo] = w
            src[r, lo] = 5
        w = orr[r]
        if w == w and B[r, hi] < w and src[r, hi] != 1 and w < B[r, hi - 1] - min_lane_m:
            B[r, hi] = w
            src[r, hi] = 5
        if lo == 0 and hi == nb - 1:
            continue
        k = hi - lo + 1
        for j in range(L):
            if j < k:
                B[r, j] = B[r, lo + j]
                src[r, j] = src[r, lo + j]
            else:
                B[r, j] = np.nan
                src[r, j] = 0
        dropped[r] = nb - k
    return dropped


def drop_walled_lanes(lm: LaneModel, obst_l, obst_r, *, keep_m: float = 0.3,
                      min_lane_m: float = 2.5, win: int = 11) -> np.ndarray:
    """Lanes beyond the things beside the road are no lanes.

    ``obst_l`` / ``obst_r``: per cross-section the innermost place (path
    frame) on the left / right where something stands beside the road (a
    wall, a kerb, a guard rail, a pier: points between a few decimetres and
    a vehicle's height above the road); NaN where nothing.  Taken as a
    running median over ``win`` cross-sections (one stray echo is no wall)
    and kept on the model (``obst_left`` / ``obst_right``).  An outermost
    lane that reaches beyond it (its outer boundary more than ``keep_m``
    past it) and of which less than ``min_lane_m`` lies inside it is
    dropped, with its outer boundary; never the lane the vehicle drives in.
    An outermost boundary that is no painted line (the seen road's end, the
    lane width) and lies beyond it moves to it (source ``beside_road``).

    Returns (n,) the number of lanes dropped per cross-section.
    """
    ol = rolling_median(np.asarray(obst_l, float), win)
    orr = rolling_median(np.asarray(obst_r, float), win)
    lm.obst_left, lm.obst_right = ol, orr
    B = np.ascontiguousarray(lm.bounds, float)
    src = np.ascontiguousarray(lm.source, np.int8)
    dropped = _walled_kernel(B, src, ol, orr, keep_m, min_lane_m)
    lm.bounds, lm.source = B, src
    lm._table = None
    return dropped


def persistent_beside(sh, obst_l, obst_r, len_m: float = 30.0):
    """Things beside the road that stay there (a wall, a guard rail, a
    pier), not a vehicle passing: per cross-section the farthest of the
    innermost places seen over +-``len_m``/2 of chainage (a vehicle
    alongside leaves the view within that; a wall does not).  NaN where the
    side was clear at some cross-section there."""
    from scipy.ndimage import maximum_filter1d, minimum_filter1d

    sh = np.asarray(sh, float)
    n = sh.size
    if n < 2:
        return np.asarray(obst_l, float), np.asarray(obst_r, float)
    step = float(np.median(np.abs(np.diff(sh)))) or 0.1
    k = int(min(max(len_m / max(step, 1e-3), 1), 4001)) | 1
    ol = np.where(np.isfinite(obst_l), obst_l, np.inf)
    orr = np.where(np.isfinite(obst_r), obst_r, -np.inf)
    ol = maximum_filter1d(ol, k, mode="nearest")
    orr = minimum_filter1d(orr, k, mode="nearest")
    return np.where(np.isfinite(ol), ol, np.nan), np.where(np.isfinite(orr), orr, np.nan)


def clip_to_beside(lm: LaneModel, obst_l, obst_r, *, min_lane_m: float = 2.5, win: int = 5) -> None:
    """Outermost boundaries that are no painted line (the seen road's end,
    the lane width) move to what stands beside the road there when they lie
    beyond it: a pier, a short wall, seen over a few cross-sections (a
    running median over ``win``; :func:`drop_walled_lanes` drops lanes only
    beyond things that stay along the drive, this moves no painted line
    and leaves every lane ``min_lane_m`` wide at least).  Kept on the model
    as ``near_left`` / ``near_right``."""
    ol = rolling_median(np.asarray(obst_l, float), win)
    orr = rolling_median(np.asarray(obst_r, float), win)
    lm.near_left, lm.near_right = ol, orr
    B, src = lm.bounds, lm.source
    nb = np.sum(np.isfinite(B), axis=1)
    ok = nb >= 2
    if not ok.any():
        return
    r = np.flatnonzero(ok)
    last = nb[r] - 1
    with np.errstate(invalid="ignore"):
        cl = (np.isfinite(ol[r]) & (B[r, 0] > ol[r]) & (src[r, 0] != SRC_LINE)
              & (ol[r] > B[r, 1] + min_lane_m) & (ol[r] > 0))
        cr = (np.isfinite(orr[r]) & (B[r, last] < orr[r]) & (src[r, last] != SRC_LINE)
              & (orr[r] < B[r, last - 1] - min_lane_m) & (orr[r] < 0))
    B[r[cl], 0] = ol[r[cl]]
    src[r[cl], 0] = SRC_WALL
    B[r[cr], last[cr]] = orr[r[cr]]
    src[r[cr], last[cr]] = SRC_WALL
    lm._table = None


def _beside_road(v, h, coef, usable, h_band, off_m):
    """Per profile scan, the innermost place on the left (v > 0) and on
    the right (v < 0) of something standing beside the road: a usable beam
    ``h_band`` above the scan's road profile (``coef``: quadratic in v),
    more than ``off_m`` across from the path; NaN where none."""
    with np.errstate(invalid="ignore"):
        hr = coef[:, :1] + coef[:, 1:2] * v + coef[:, 2:3] * v * v
        hov = h - hr
        ob = usable & np.isfinite(hov) & (hov > h_band[0]) & (hov < h_band[1]) & (np.abs(v) > off_m)
        left = np.min(np.where(ob & (v > 0), v, np.inf), axis=1)
        right = np.max(np.where(ob & (v < 0), v, -np.inf), axis=1)
    return np.where(np.isfinite(left), left, np.nan), np.where(np.isfinite(right), right, np.nan)
