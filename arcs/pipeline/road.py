"""Road points: which beams of a profile scan are the road, and the road
under the wheels.

Road points are classified per profile scan (no cross-scan state, so
chunking cannot change them) by a robust quadratic profile fit (crossfall,
crown) over the downward beams (:func:`classify_road`, marked in the cloud
by :func:`mark_road`); the wheel contacts come from the trajectory
(:func:`wheel_points`).  Entry point: :func:`classify_road`.

The road's concepts each have their module, re-exported here:

- :mod:`arcs.pipeline.path_frame`: path coordinates (s, sh, v, h) of every
  point, :class:`PathFrame`;
- :mod:`arcs.pipeline.local_fit`: the road height under any place, a local
  robust plane fit over the road points of neighbouring scans and beams
  (:func:`local_fit`);
- :mod:`arcs.pipeline.blind_road`: under the scanner's blind sector, the
  highest of the carriageway shapes that fit the road seen on either side
  and the wheel contacts (:class:`BlindShapes`).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from arcs.pipeline.blind_road import (
    BLIND,
    FAMILIES,
    OBS_GL,
    OBS_GR,
    OBS_HL,
    OBS_HR,
    OBS_MW,
    OBS_SW,
    BlindShapes,
)
from arcs.pipeline.local_fit import local_fit
from arcs.pipeline.path_frame import PathFrame, _scan_s, cloud_path_coords, flat_path_coords
from arcs.pipeline.types import CLS_NOISE, CLS_ROAD, SensorCloud, Trajectory

__all__ = ["PathFrame", "RoadFit", "classify_road", "wheel_points", "mark_road", "local_fit",
           "cloud_path_coords", "flat_path_coords", "BlindShapes", "BLIND", "FAMILIES",
           "OBS_HR", "OBS_GR", "OBS_HL", "OBS_GL", "OBS_MW", "OBS_SW", "_scan_s"]


class RoadFit:
    """Result of :func:`classify_road` for one profile cloud (per scan)."""

    def __init__(self, road, coef, sigma, left, right):
        self.road = road      # (S, B) bool road points
        self.coef = coef      # (S, 3) common line h = c0 + c1 v (+ 0 v^2) (m)
        self.sigma = sigma    # (S,) robust residual scale of the road points (m)
        self.left = left      # (S,) leftmost road point v (m), NaN when none
        self.right = right    # (S,) rightmost road point v (m)


@njit(cache=True)
def _slope_through_path(w, vv, hh):
    """Weighted least-squares slope of a line h = c1 v through the path's
    own place (v = 0, h = 0) over one row's beams."""
    a = 1e-9
    b = 0.0
    for j in range(w.size):
        if w[j] != 0.0:
            a += w[j] * vv[j] * vv[j]
            b += w[j] * vv[j] * hh[j]
    return b / a


@njit(cache=True)
def _wls_line(w, vv, hh, lo, hi):
    """Weighted least-squares line h = c0 + c1 v over beams [lo, hi) of one
    row (the arithmetic of _batched_fit with k = 2): (c0, c1, ok)."""
    a00 = 0.0
    a01 = 0.0
    a11 = 0.0
    b0 = 0.0
    b1 = 0.0
    for j in range(lo, hi):
        wj = w[j]
        if wj != 0.0:
            x = vv[j]
            a00 += wj
            a01 += wj * x
            a11 += wj * x * x
            b0 += wj * hh[j]
            b1 += wj * x * hh[j]
    a00 += 1e-9
    a11 += 1e-9
    det = a00 * a11 - a01 * a01
    if not det > 1e-12:
        return 0.0, 0.0, False
    return (a11 * b0 - a01 * b1) / det, (a00 * b1 - a01 * b0) / det, True


@njit(cache=True)
def _classify_kernel(v, h, usable, origin_h, origin_v, has_ov, band_m, tol_m, noise_below_m,
                     road, noise, coef, sigma, left, right):
    """classify_road per scan (see there); outputs filled in place."""
    S, B = v.shape
    cand = np.zeros(B, np.bool_)
    vv = np.zeros(B)
    hh = np.zeros(B)
    w = np.zeros(B)
    ws = np.zeros(B)
    res = np.zeros(B)
    side_l = np.zeros(B, np.bool_)
    a = np.empty(B)
    scales = (0.4, 0.15, 0.08, 0.05)
    side_scales = (0.05, 0.04)
    for r in range(S):
        for j in range(B):
            hj = h[r, j]
            c = usable[r, j] and np.isfinite(hj) and abs(hj) < band_m and hj < origin_h[r] - 0.5
            cand[j] = c
            vv[j] = v[r, j] if c else 0.0
            hh[j] = hj if c else 0.0
            w[j] = 1.0 if c else 0.0
            side_l[j] = (v[r, j] > origin_v[r]) if has_ov else True
        c0 = 0.0
        c1 = 0.0
        # 1. one robust crossfall line (Tukey biweight, shrinking scale).
        # At the wide first scales the line runs through the path's own
        # place (v = 0, h = 0: the reference point rides on the road, a
        # crown's chord within a few cm), only its slope fitted: a kerb or
        # walkway next to the scanner holds more beams than the far road
        # and would otherwise draw the line onto itself
        for scale in scales:
            if scale >= 0.15:
                c0, c1 = 0.0, _slope_through_path(w, vv, hh)
            else:
                c0, c1, ok = _wls_line(w, vv, hh, 0, B)
            for j in range(B):
                u = (hh[j] - (c0 + c1 * vv[j])) / scale
                u = min(max(u, -1.0), 1.0)
                w[j] = (1 - u * u) ** 2 if cand[j] else 0.0
        # 2. each side its own line, started from the common one
        for side in (True, False):
            for j in range(B):
                ws[j] = w[j] if side_l[j] == side else 0.0
            s0, s1 = c0, c1
            for scale in side_scales:
                d0, d1, ok2 = _wls_line(ws, vv, hh, 0, B)
                n_in = 0
                for j in range(B):
                    if ws[j] > 0.1:
                        n_in += 1
                if ok2 and n_in >= 8:
                    s0, s1 = d0, d1
                else:
                    s0, s1 = c0, c1
                for j in range(B):
                    u = (hh[j] - (s0 + s1 * vv[j])) / scale
                    u = min(max(u, -1.0), 1.0)
                    ws[j] = (1 - u * u) ** 2 if (cand[j] and side_l[j] == side) else 0.0
            for j in range(B):
                if side_l[j] == side:
                    res[j] = hh[j] - (s0 + s1 * vv[j])
        # robust scale of the inliers
        na = 0
        for j in range(B):
            if cand[j] and abs(res[j]) < 0.05:
                a[na] = abs(res[j])
                na += 1
        sg = 1.4826 * np.median(a[:na]) if na > 0 else tol_m / 3
        sigma[r] = sg
        tol = max(tol_m, 3 * sg)
        nr = 0
        for j in range(B):
            rd = cand[j] and abs(res[j]) <= tol
            road[r, j] = rd
            if rd:
                nr += 1
        lf = np.nan
        rt = np.nan
        if nr < 5:
            for j in range(B):
                road[r, j] = False
        else:
            for j in range(B):
                if road[r, j]:
                    x = v[r, j]
                    if not lf >= x:
                        lf = x
                    if not rt <= x:
                        rt = x
        # the road under the vehicle is road, seen or not: a side of the
        # scanner without a road point (a walkway, a wall beside the blind
        # sector) still holds the blind sector's far edge (its height off
        # the scanner's lateral)
        if has_ov and nr >= 5:
            if not rt < origin_v[r]:
                rt = origin_v[r] - origin_h[r]
            if not lf > origin_v[r]:
                lf = origin_v[r] + origin_h[r]
        left[r] = lf
        right[r] = rt
        lim = -max(noise_below_m, 5 * sg)
        for j in range(B):
            noise[r, j] = cand[j] and res[j] < lim
        coef[r, 0] = c0
        coef[r, 1] = c1
        coef[r, 2] = 0.0


def classify_road(v, h, origin_h, usable, *, origin_v=None, band_m: float = 0.8,
                  tol_m: float = 0.04, noise_below_m: float = 0.25) -> RoadFit:
    """Find the road points of each profile scan.

    Robust (iteratively reweighted, Tukey biweight with shrinking scale)
    crossfall line ``h(v) = c0 + c1 v`` of the downward beams near the path
    height, then one line on each side of the scanner (a crown, a change of
    crossfall); road = residual within ``max(tol_m, 3 sigma)``.  Ruts
    (1-3 cm) stay inside the tolerance and are kept by the local road fit
    later; wall bases and kerbs are rejected.  Per scan, compiled: no state
    crosses scans, so chunking cannot change the result.

    Parameters
    ----------
    v, h : (S, B) float64
        Lateral offset and height above the path (m), NaN without echo.
    origin_h : (S,) float64
        Height of the scanner above the path (m): only beams ending below
        the scanner by more than 0.5 m are road candidates.
    origin_v : (S,) float64, optional
        Lateral of the scanner (m): splits the scan into its two sides.
    usable : (S, B) bool
    band_m : float
        Candidate band around the path height (m).
    tol_m : float
        Minimum residual tolerance of a road point (m).
    noise_below_m : float
        Points this far below the fitted road are noise (multipath, puddle
        reflections).

    Returns
    -------
    RoadFit
    """
    v = np.ascontiguousarray(v, float)
    h = np.ascontiguousarray(h, float)
    S, B = v.shape
    road = np.zeros((S, B), bool)
    noise = np.zeros((S, B), bool)
    coef = np.zeros((S, 3))
    sigma = np.zeros(S)
    left = np.full(S, np.nan)
    right = np.full(S, np.nan)
    has_ov = origin_v is not None
    o_v = np.ascontiguousarray(origin_v if has_ov else np.zeros(S), float)
    _classify_kernel(v, h, np.ascontiguousarray(usable, bool), np.ascontiguousarray(origin_h, float),
                     o_v, has_ov, float(band_m), float(tol_m), float(noise_below_m),
                     road, noise, coef, sigma, left, right)
    fit = RoadFit(road, coef, sigma, left, right)
    fit.noise = noise
    return fit


def wheel_points(frame: PathFrame, traj: Trajectory, track_m: float, step_m: float = 0.25):
    """Road points under the wheels from the trajectory.

    The reference point is on the ground under the rear axle centre; the
    wheel contact points are at +-track/2 along the vehicle y axis, so they
    lie on the road wherever the vehicle drove (this fills the profile
    scanner's blind sector straight down).

    Returns
    -------
    sh, v, h : (M,) float64 path coordinates of wheel contacts every ``step_m``.
    """
    from scipy.spatial.transform import Rotation

    s = np.asarray(traj.chainage, float)
    keep = np.r_[True, np.diff(s) > 1e-6]
    s, _pos, quat = s[keep], np.asarray(traj.pos)[keep], np.asarray(traj.quat)[keep]
    if s.size < 2:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    grid = np.arange(s[0], s[-1], step_m)
    idx = np.clip(np.searchsorted(s, grid), 0, s.size - 1)
    R = Rotation.from_quat(quat[idx])
    out = []
    for side in (+0.5, -0.5):
        off = R.apply(np.array([0.0, side * track_m, 0.0]))
        p = frame.pos(grid) + off
        sh, v, h = frame.project_h(p, grid)
        out.append((sh, v, h))
    sh = np.concatenate([o[0] for o in out])
    v = np.concatenate([o[1] for o in out])
    h = np.concatenate([o[2] for o in out])
    return sh, v, h


def mark_road(cloud: SensorCloud, fit: RoadFit) -> None:
    """Set ``cloud.cls`` for road and noise points in place."""
    cloud.cls[fit.road] = CLS_ROAD
    cloud.cls[fit.noise & ~fit.road] = CLS_NOISE


