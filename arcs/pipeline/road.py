"""Road surface: path coordinates, road-point classification, road height.

Every point is described in *path coordinates* relative to the vehicle
reference point's path (the Trajectory):

- ``s``  contract chainage of the place: chainage of the path point whose
  cross-section (plane through it perpendicular to the 3D path) contains it
  (CONTRACT section 2);
- ``sh`` chainage of the path point whose *vertical* cross-section contains
  it (projection with the horizontal tangent).  Plumb clearances, lane
  membership and the road lookup use ``sh``: a point and the road straight
  below it share ``sh`` exactly, on a grade they do not share ``s``;
- ``v``  lateral offset, horizontal, positive to the left of the direction
  of travel, m;
- ``h``  height above the path's reference point at ``sh`` (z - P_z), m.

Road points are classified per profile scan (no cross-scan state, so
chunking cannot change them) by a robust quadratic profile fit (crossfall,
crown) over the downward beams.  The road height under any place is then a
local robust plane fit over the road points of neighbouring scans and
beams (:func:`local_fit`).  Under the scanner's blind sector it is the
highest of the carriageway shapes (plane, crown, rounded crown) that fit
the road seen on either side and the wheel contacts from the trajectory
(:class:`BlindShapes`), with an error covering their spread.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from arcs.pipeline.types import CLS_NOISE, CLS_ROAD, SensorCloud, Trajectory

__all__ = ["PathFrame", "RoadFit", "classify_road", "wheel_points"]


class PathFrame:
    """Path coordinates along a Trajectory.

    Parameters
    ----------
    traj : Trajectory
        Survey-frame path of the reference point.  Samples whose chainage
        does not increase (vehicle standing) are dropped for the geometry.
    """

    def __init__(self, traj: Trajectory):
        s = np.asarray(traj.chainage, float)
        p = np.asarray(traj.pos, float)
        keep = np.r_[True, np.diff(s) > 1e-6]
        keep &= np.isfinite(s) & np.all(np.isfinite(p), axis=1)
        ss = s[keep]
        pp = p[keep]
        if ss.size < 2:
            # a standing vehicle: any direction; use the vehicle heading
            ss = np.array([s[0], s[0] + 1.0])
            pp = np.vstack([p[0], p[0] + [1.0, 0, 0]])
        t = np.gradient(pp, ss, axis=0)
        T = t / np.linalg.norm(t, axis=1, keepdims=True)
        th = T[:, :2] / np.linalg.norm(T[:, :2], axis=1, keepdims=True)
        # np.interp's segment slopes (it computes them the same way)
        ds = np.diff(ss)[:, None]
        # the path is held once, in the table the compiled projections read;
        # p, T and Th are views of it (a long drive's trajectory is large)
        self.tab = _path_table(ss, pp, T, th, np.diff(pp, axis=0) / ds, np.diff(T, axis=0) / ds,
                               np.diff(th, axis=0) / ds)
        del pp, T, th, t
        self.s = ss
        self.p = self.tab[:, _P:_P + 3]
        self.T = self.tab[:, _T:_T + 3]
        self.Th = self.tab[:, _TH:_TH + 2]
        self.t_traj = np.asarray(traj.t, float)
        self.s_traj = s
        self.traj = traj

    # -- interpolation ------------------------------------------------------
    def _interp(self, s, arr):
        s = np.asarray(s, float)
        out = np.empty(s.shape + (arr.shape[1],))
        for k in range(arr.shape[1]):        # 2-3 components, not a per-point loop
            out[..., k] = np.interp(s, self.s, arr[:, k])
        return out

    def pos(self, s):
        """Reference-point position (..., 3) at chainage ``s`` (linear in s)."""
        s = np.asarray(s, float)
        p = self._interp(s, self.p)
        # linear extrapolation beyond the ends (scanner behind the start)
        lo, hi = s < self.s[0], s > self.s[-1]
        if np.any(lo):
            p[lo] = self.p[0] + (s[lo] - self.s[0])[:, None] * self.T[0]
        if np.any(hi):
            p[hi] = self.p[-1] + (s[hi] - self.s[-1])[:, None] * self.T[-1]
        return p

    def tangent(self, s):
        t = self._interp(s, self.T)
        return t / np.linalg.norm(t, axis=-1, keepdims=True)

    def htangent(self, s):
        t = self._interp(s, self.Th)
        return t / np.linalg.norm(t, axis=-1, keepdims=True)

    def chainage_at(self, t):
        """Vehicle chainage (m) at host times ``t`` (s)."""
        return np.interp(t, self.t_traj, self.s_traj)

    # -- projection ---------------------------------------------------------
    @staticmethod
    def _points(xyz, s0, sel):
        xyz = np.asarray(xyz, float)
        flat = np.ascontiguousarray(xyz.reshape(-1, 3))
        if sel is None:
            shape = xyz.shape[:-1]
            sel = np.arange(flat.shape[0])
        else:
            sel = np.ascontiguousarray(sel, np.int64).reshape(-1)
            shape = sel.shape
        s0 = np.ascontiguousarray(np.broadcast_to(np.asarray(s0, float), shape)).reshape(-1)
        return flat, sel, s0, shape

    def project(self, xyz, s0, iters: int = 3, sel=None):
        """Contract chainage ``s`` of survey points ``xyz`` (..., 3).

        Newton steps on ``(xyz - P(s)) . T(s) = 0`` from the guess ``s0``
        (compiled: the same arithmetic as :meth:`pos` and :meth:`tangent`,
        with the path segment found by a short walk from the previous point's).
        With ``sel`` (n,) only the points ``xyz.reshape(-1, 3)[sel]`` (read in
        place, not copied), and ``s0`` is per selected point.
        """
        flat, sel, s0, shape = self._points(xyz, s0, sel)
        s = _project_3d(self.tab, flat, sel, s0, iters)
        return s.reshape(shape)

    def project_h(self, xyz, s0, iters: int = 3, sel=None):
        """Chainage ``sh`` of the vertical cross-section containing ``xyz``,
        lateral ``v`` (m, left positive) and height ``h`` above the path (m);
        ``sel`` as in :meth:`project`."""
        flat, sel, s0, shape = self._points(xyz, s0, sel)
        s, v, h = _project_h(self.tab, flat, sel, s0, iters)
        return s.reshape(shape), v.reshape(shape), h.reshape(shape)

    def to_survey(self, sh, v, h=0.0):
        """Survey-frame point at path coordinates (sh, v, h) (inverse of project_h)."""
        p = self.pos(sh)
        t = self.htangent(sh)
        out = p.copy()
        out[..., 0] += -t[..., 1] * v
        out[..., 1] += t[..., 0] * v
        out[..., 2] += h
        return out


# -- compiled path projection ---------------------------------------------
# The arithmetic of PathFrame.pos / tangent / htangent (np.interp's
# slope * (x - xp[j]) + fp[j] with its own precomputed slopes, the norm
# sqrt(x0*x0 + x1*x1 + x2*x2)), point by point: each point's segment is found
# by a short walk from the previous point's instead of a binary search over the whole
# trajectory per component and Newton step, and no (N, 3) temporaries.  Only
# the dot product's summation order differs from np.einsum (1 ulp of s).
# The per-point helpers are inlined (inline='always') and read the path from
# one table (PathFrame.tab): every array handed to a helper costs a
# reference-count increment and decrement per call, which with the seven
# path arrays cost ~8x the arithmetic.

# columns of PathFrame.tab: chainage, position, tangent, horizontal tangent,
# and np.interp's slopes of the last three per segment (the last row's
# slopes repeat the row before: never read, a point at or past the end holds
# the tangent)
_S, _P, _T, _TH, _PSL, _TSL, _THSL = 0, 1, 4, 7, 9, 12, 15
_TAB_COLS = 17


def _path_table(s, p, T, Th, sl_p, sl_T, sl_Th):
    """PathFrame.tab from its arrays (n rows, slopes padded to n)."""
    n = s.size
    tab = np.empty((n, _TAB_COLS))
    tab[:, _S] = s
    tab[:, _P:_P + 3] = p
    tab[:, _T:_T + 3] = T
    tab[:, _TH:_TH + 2] = Th
    for c, sl, w in ((_PSL, sl_p, 3), (_TSL, sl_T, 3), (_THSL, sl_Th, 2)):
        tab[:n - 1, c:c + w] = sl
        tab[n - 1, c:c + w] = sl[-1]
    return tab


@njit(cache=True, inline="always")
def _node(tab, s, j):
    """Where chainage ``s`` lies on the path, from the previous point's
    segment ``j``: (k, dd, inside, j) with the interpolation node k (the
    segment inside the path, else the end held: the tangent held and the
    position extrapolated along it) and dd = s - xp[k].  NaN stays NaN."""
    n = tab.shape[0]
    if s < tab[0, 0]:
        return 0, s - tab[0, 0], False, j
    if s >= tab[n - 1, 0]:          # at or past the end (dd = 0 at the end: P exactly)
        return n - 1, s - tab[n - 1, 0], False, j
    j = min(max(j, 0), n - 2)
    while tab[j, 0] > s:
        j -= 1
    while tab[j + 1, 0] <= s:
        j += 1
    return j, s - tab[j, 0], True, j


@njit(cache=True, inline="always")
def _p3_one(tab, x0, x1, x2, s, j, iters):
    """One point of PathFrame.project from the guess ``s`` and the path
    segment ``j`` of the previous point: (s, j)."""
    for _ in range(iters):
        k, dd, inside, j = _node(tab, s, j)
        if inside:
            t0 = tab[k, _TSL] * dd + tab[k, _T]
            t1 = tab[k, _TSL + 1] * dd + tab[k, _T + 1]
            t2 = tab[k, _TSL + 2] * dd + tab[k, _T + 2]
            q = _PSL
        else:
            t0, t1, t2 = tab[k, _T], tab[k, _T + 1], tab[k, _T + 2]
            q = _T
        p0 = tab[k, _P] + dd * tab[k, q]
        p1 = tab[k, _P + 1] + dd * tab[k, q + 1]
        p2 = tab[k, _P + 2] + dd * tab[k, q + 2]
        nrm = np.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
        d = (x0 - p0) * (t0 / nrm)
        d += (x1 - p1) * (t1 / nrm)
        d += (x2 - p2) * (t2 / nrm)
        s = s + d
    return s, j


@njit(cache=True, inline="always")
def _ph_one(tab, x0, x1, x2, s, j, iters):
    """One point of PathFrame.project_h from the guess ``s`` and the path
    segment ``j`` of the previous point: (sh, v, h, j)."""
    out_s = out_v = out_h = np.nan
    for it in range(iters + 1):
        k, dd, inside, j = _node(tab, s, j)
        if inside:
            t0 = tab[k, _THSL] * dd + tab[k, _TH]
            t1 = tab[k, _THSL + 1] * dd + tab[k, _TH + 1]
            q = _PSL
        else:
            t0, t1 = tab[k, _TH], tab[k, _TH + 1]
            q = _T
        p0 = tab[k, _P] + dd * tab[k, q]
        p1 = tab[k, _P + 1] + dd * tab[k, q + 1]
        p2 = tab[k, _P + 2] + dd * tab[k, q + 2]
        nrm = np.sqrt(t0 * t0 + t1 * t1)
        t0 = t0 / nrm
        t1 = t1 / nrm
        d0 = x0 - p0
        d1 = x1 - p1
        if it < iters:
            s = s + (d0 * t0 + d1 * t1)
        else:
            out_s = s
            out_v = -d0 * t1 + d1 * t0
            out_h = x2 - p2
    return out_s, out_v, out_h, j


@njit(cache=True, inline="always")
def _tz(tab, k, dd, inside):
    """Vertical component of the (unnormalised) 3D tangent at a node."""
    return tab[k, _TSL + 2] * dd + tab[k, _T + 2] if inside else tab[k, _T + 2]


@njit(cache=True, inline="always")
def _seek(tab, s, s_prev, j):
    """The path segment to start a point's walk from: the previous point's
    ``j`` when its guess ``s_prev`` lay within a metre, else searched
    (np.searchsorted(xp, s, side='right') - 1, kept inside the path)."""
    if not abs(s - s_prev) < 1.0:
        lo = 0
        hi = tab.shape[0]
        while lo < hi:              # first row with chainage > s (NaN: the end)
            mid = (lo + hi) // 2
            if tab[mid, 0] <= s:
                lo = mid + 1
            else:
                hi = mid
        if s != s:
            lo = tab.shape[0]
        j = min(max(lo - 1, 0), tab.shape[0] - 2)
    return j


@njit(cache=True)
def _project_3d(tab, xyz, sel, s0, iters):
    """PathFrame.project, point by point (see the comment above); point i
    is row ``sel[i]`` of ``xyz``."""
    m = sel.size
    out = np.empty(m)
    j = 0
    for i in range(m):
        k = sel[i]
        s = s0[i]
        j = _seek(tab, s, s0[i - 1] if i > 0 else np.nan, j)
        out[i], j = _p3_one(tab, xyz[k, 0], xyz[k, 1], xyz[k, 2], s, j, iters)
    return out


@njit(cache=True)
def _project_h(tab, xyz, sel, s0, iters):
    """PathFrame.project_h, point by point (see the comment above); point i
    is row ``sel[i]`` of ``xyz``."""
    m = sel.size
    out_s = np.empty(m)
    out_v = np.empty(m)
    out_h = np.empty(m)
    j = 0
    for i in range(m):
        k = sel[i]
        s = s0[i]
        j = _seek(tab, s, s0[i - 1] if i > 0 else np.nan, j)
        out_s[i], out_v[i], out_h[i], j = _ph_one(tab, xyz[k, 0], xyz[k, 1], xyz[k, 2], s, j, iters)
    return out_s, out_v, out_h


def cloud_path_coords(frame: PathFrame, cloud: SensorCloud, with_s: bool = True):
    """Path coordinates of every beam of a cloud.

    Parameters
    ----------
    with_s : bool
        Also the contract chainage ``s`` of every beam; without it ``s`` is
        None.

    Returns
    -------
    s, sh, v, h : (S, B) float64
        Contract chainage, vertical-section chainage, lateral (left +) and
        height above the path, m.  NaN where the beam has no echo.
    """
    S, B = cloud.shape
    guess = np.broadcast_to(_scan_s(frame, cloud)[:, None], (S, B))
    xyz = cloud.xyz
    s = frame.project(xyz, guess) if with_s else None
    sh, v, h = frame.project_h(xyz, guess)
    bad = ~cloud.usable
    for a in (s, sh, v, h):
        if a is not None:
            a[bad] = np.nan
    return s, sh, v, h


def flat_path_coords(frame: PathFrame, cloud: SensorCloud, mask=None):
    """Path coordinates of the usable beams of a cloud only, as flat arrays.

    A scan without echoes costs nothing here (most of the detail scanner's
    scans outside structures).  The numbers are those of
    :func:`cloud_path_coords` at the same beams.

    Parameters
    ----------
    mask : (S, B) bool, optional
        Restrict further (default: ``cloud.usable``).

    Returns
    -------
    ri, flat : (n,) int64 row of each point and its index into the
        flattened (S * B) beams (row-major order)
    sh, v, h : (n,) float64 (m)
    scan_s : (S,) float64 chainage of each scan's cross-section (the Newton guess)
    """
    m = cloud.usable if mask is None else (cloud.usable & mask)
    S, B = m.shape
    flat = np.flatnonzero(m)
    ri = flat // B
    scan_s = _scan_s(frame, cloud)
    if ri.size == 0:
        z = np.zeros(0)
        return ri, flat, z, z.copy(), z.copy(), scan_s
    sh, v, h = frame.project_h(cloud.xyz, scan_s[ri], sel=flat)
    return ri, flat, sh, v, h, scan_s


def _scan_s(frame: PathFrame, cloud: SensorCloud):
    """Chainage of each scan's cross-section (the Newton guess of its beams)."""
    t0 = cloud.t[:, 0] if cloud.t.ndim == 2 else cloud.t
    return frame.project(cloud.origin, frame.chainage_at(t0))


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


def local_fit(q_s, q_v, p_s, p_v, p_z, rad_s: float, rad_v: float, sigma: float, *,
              tree=None, k_up: float = 2.5, k_down: float = 4.0, min_n: int = 1,
              ridge: float = 0.3, iters: int = 3, start=None, full: bool = False,
              widen: float = 1.0):
    """Robust local plane fit of a surface z(s, v) at query places.

    For every query, the points within the ellipse ``(ds/rad_s)^2 +
    (dv/rad_v)^2 <= 1`` (neighbouring scans and neighbouring beams) are fitted
    with ``z = a + b ds + c dv``; the window keeps points within
    ``[-k_down, +k_up] sigma`` of the current fit, starting from the third
    lowest point, so that a higher surface in the neighbourhood (a girder's
    face above its soffit, a crossbar above a hanging pole) and isolated
    low outliers do not pull the fit.  The slopes carry a small ridge so a
    neighbourhood inside one scan still gives a level fit.

    Parameters
    ----------
    q_s, q_v : (Q,) query places (m)
    p_s, p_v, p_z : (P,) points (m)
    rad_s, rad_v : neighbourhood half sizes along and across (m)
    sigma : float
        Noise of a point's z (m): sets the window.
    tree : scipy.spatial.cKDTree, optional
        A tree over ``(p_s / rad_s, p_v / rad_v)`` to reuse.
    start : (Q,) float64, optional
        Where the window starts per query (NaN: the third lowest point).

    widen : float
        The window of the first fit is this many times wider, narrowing to
        ``[-k_down, +k_up] sigma`` by the last (a sloping neighbourhood: the
        level start would cut off its high side and flatten the slope).
    full : bool
        Also return the across slope: ``(a, se, n, rms, c, se_c)`` with
        ``c`` the fitted dz/dv (m/m) and ``se_c`` its standard error.

    Returns
    -------
    a : (Q,) fitted z at the query (NaN with fewer than ``min_n`` points)
    se : (Q,) its standard error from the residual scale (m)
    n : (Q,) int, points used
    rms : (Q,) residual RMS of the used points (m)
    """
    from scipy.spatial import cKDTree

    q_s = np.asarray(q_s, float)
    q_v = np.asarray(q_v, float)
    nq = q_s.size
    a = np.full(nq, np.nan)
    se = np.full(nq, np.nan)
    n_used = np.zeros(nq, int)
    rms = np.full(nq, np.nan)
    if nq == 0 or len(p_s) == 0:
        return (a, se, n_used, rms, a.copy(), se.copy()) if full else (a, se, n_used, rms)
    if tree is None:
        tree = cKDTree(np.c_[np.asarray(p_s) / rad_s, np.asarray(p_v) / rad_v])
    if hasattr(tree, "query_csr"):       # arcs.pipeline.neighbours.SweepIndex
        counts, idx = tree.query_csr(np.c_[q_s / rad_s, q_v / rad_v], 1.0)
        tot = int(counts.sum())
    else:
        lists = tree.query_ball_point(np.c_[q_s / rad_s, q_v / rad_v], r=1.0)
        counts = np.fromiter(map(len, lists), int, count=nq)
        tot = int(counts.sum())
        import itertools
        idx = np.fromiter(itertools.chain.from_iterable(lists), int, count=tot)
    if tot == 0:
        return (a, se, n_used, rms, a.copy(), se.copy()) if full else (a, se, n_used, rms)
    qi = np.repeat(np.arange(nq), counts)
    ds = (np.asarray(p_s)[idx] - q_s[qi]) / rad_s
    dv = (np.asarray(p_v)[idx] - q_v[qi]) / rad_v
    z = np.asarray(p_z, float)[idx]
    # start: the third lowest point of each neighbourhood
    order = np.lexsort((z, qi))
    first = np.r_[0, np.cumsum(counts)[:-1]]
    pick = first + np.minimum(2, np.maximum(counts - 1, 0))
    a0 = np.full(nq, np.nan)
    has = counts > 0
    a0[has] = z[order[pick[has]]]
    if start is not None:
        st = np.asarray(start, float)
        a0 = np.where(np.isfinite(st), st, a0)
    fit_b = np.zeros(nq)
    fit_c = np.zeros(nq)
    fit_a = a0
    w = None
    for it in range(iters + 1):
        res = z - (fit_a[qi] + fit_b[qi] * ds + fit_c[qi] * dv)
        f = widen ** (1.0 - it / iters) if (widen != 1.0 and it < iters) else 1.0
        w = ((res <= f * k_up * sigma) & (res >= -f * k_down * sigma)).astype(float)
        if it == iters:
            break
        def S(x, w=w):
            return np.bincount(qi, weights=w * x, minlength=nq)

        s0, s1, s2 = S(1.0), S(ds), S(dv)
        s11, s12, s22 = S(ds * ds), S(ds * dv), S(dv * dv)
        b0, b1, b2 = S(z), S(z * ds), S(z * dv)
        A = np.empty((nq, 3, 3))
        A[:, 0, 0], A[:, 0, 1], A[:, 0, 2] = s0, s1, s2
        A[:, 1, 0], A[:, 1, 1], A[:, 1, 2] = s1, s11 + ridge, s12
        A[:, 2, 0], A[:, 2, 1], A[:, 2, 2] = s2, s12, s22 + ridge
        A[:, 0, 0] += 1e-12
        rhs = np.stack([b0, b1, b2], axis=1)
        ok = s0 > 0
        sol = np.full((nq, 3), np.nan)
        sol[ok] = np.linalg.solve(A[ok], rhs[ok][..., None])[..., 0]
        fit_a, fit_b, fit_c = sol[:, 0], sol[:, 1], sol[:, 2]
        inv00 = np.full(nq, np.nan)
        inv22 = np.full(nq, np.nan)
        inv = np.linalg.inv(A[ok])
        inv00[ok] = inv[:, 0, 0]
        inv22[ok] = inv[:, 2, 2]
    n_used = np.bincount(qi, weights=w, minlength=nq).astype(int)
    r2 = np.bincount(qi, weights=w * res * res, minlength=nq)
    with np.errstate(all="ignore"):
        rms = np.sqrt(r2 / np.maximum(n_used, 1))
        # standard error of a: the nominal noise (a residual RMS of few
        # points is itself too noisy to trust), inflated by a larger RMS
        scale = np.maximum(sigma, rms)
        se = scale * np.sqrt(inv00)
    good = n_used >= min_n
    a = np.where(good, fit_a, np.nan)
    se = np.where(good, se, np.nan)
    if full:
        with np.errstate(all="ignore"):
            c = np.where(good, fit_c / rad_v, np.nan)
            se_c = np.where(good, scale * np.sqrt(inv22) / rad_v, np.nan)
        return a, se, n_used, rms, c, se_c
    return a, se, n_used, rms


# -- the road the profile scanner did not see -------------------------------
# Observations of one cross-section (columns of BlindShapes' ``obs``/``se``):
# the scanned road on the right of the blind sector (height at c_r, slope),
# on its left (height at c_l, slope), and the wheel contacts from the
# trajectory (mean height of the two, slope between them).
OBS_HR, OBS_GR, OBS_HL, OBS_GL, OBS_MW, OBS_SW = range(6)
FAMILIES = ("plane", "crown", "camber")
# what the blind-sector fit assumes (m, m/m): the scanned road's width on
# either side whose slope is fitted (from slope_rad_s_m each way along: the
# crossfall changes slowly along the road), and whose height is fitted next
# to the blind edge (over 2 edge_half_m, the road's own neighbourhood
# along); floors of the side heights' and slopes'
# errors (the road beyond the edge is a line only so far); the body's
# bounce on its springs and roll on them (the wheel contacts come from the
# body's pose: their mean height is off by the bounce, a road's ruts sit
# within it; their slope by the roll)
BLIND = dict(side_span_m=1.5, edge_half_m=0.3, side_min_pts=8, slope_rad_s_m=2.4, se_h_floor_m=0.0015, se_g_floor=0.002,
             bounce_m=0.015, roll=0.003)


def _rows_plane(v):
    v = np.asarray(v, float)
    return np.stack([np.ones_like(v), v], axis=-1)


def _rows_camber(v, e_r, e_l):
    """Design rows of a parabola between the blind edges, continued by its
    tangents beyond them: f = a + b v + c u (2 v - u), u = clip(v, e_r, e_l)."""
    v = np.asarray(v, float)
    u = np.clip(v, e_r, e_l)
    return np.stack([np.ones_like(v), v, u * (2 * v - u)], axis=-1)


def _rows_crown(v, vc):
    """Design rows of two planes meeting at the crest (or trough) vc:
    f = a + b_l (v - vc) left of it, a + b_r (v - vc) right of it."""
    v = np.asarray(v, float)
    d = v - vc
    left = d >= 0
    return np.stack([np.ones_like(v), np.where(left, d, 0.0), np.where(left, 0.0, d)], axis=-1)


class BlindShapes:
    """The shapes a carriageway can have under the profile scanner's blind
    sector, fitted per cross-section to what is known there.

    Families (each a least-squares fit to the observations that exist):

    - ``plane``: one-way crossfall, ``a + b v``;
    - ``crown``: two planes meeting at a crest (or a trough) anywhere in the
      blind sector, centred or off-centre (the crest's place searched on a
      grid, the planes fitted at each);
    - ``camber``: a rounded (parabolic) crown between the blind edges,
      continued by its tangents beyond them;
    - with ``crown``, its crest rounded by a parabola over ``round_m``
      either way (the wheels, ~0.8 m from the vehicle's centre, cannot
      tell it from the sharp one: it enters the spread).

    The two crowned families need the scanned road on both sides, or on
    one side where the plane does not fit it and the wheels.  The
    wheel contacts' mean height carries the body's bounce on its springs
    (``se`` of :data:`OBS_MW`: a road with ruts sits within it too), their
    slope the body's roll on them.

    A family is admissible when its chi-square passes ``p`` for its
    degrees of freedom; when none does, all are, with their covariances
    scaled by the best one's chi-square per degree of freedom.  The road
    reported is the highest admissible one (a higher road leaves a lower
    clearance: the safe side) and its standard error covers the spread of
    the admissible ones: sqrt(se_highest^2 + (spread / 2)^2).

    Parameters
    ----------
    e_r, e_l : (R,) blind-sector edges (m, right < left)
    c_r, c_l : (R,) lateral where the side heights are given (m)
    tw : float, half the wheel track (m)
    obs, se : (R, 6) observations and their standard errors (NaN or inf
        where missing)
    p : float, chi-square probability of an admissible family
    n_crest : int, crest places searched across the blind sector
    g_firm : float, a side's slope error up to which it counts as seen for
        the crowned families (the seen road beside the blind sector wide
        enough to show its slope)
    """

    def __init__(self, e_r, e_l, c_r, c_l, tw, obs, se, p: float = 0.99, n_crest: int = 41,
                 g_firm: float = 0.005, round_m: float = 1.0):
        from scipy.special import chdtri

        e_r = np.asarray(e_r, float)
        e_l = np.asarray(e_l, float)
        c_r = np.asarray(c_r, float)
        c_l = np.asarray(c_l, float)
        obs = np.asarray(obs, float)
        se = np.asarray(se, float)
        R = e_r.size
        self.round_m = float(round_m)
        self.e_r, self.e_l = e_r, e_l
        self.obs, self.se = obs, se
        ok = np.isfinite(obs) & np.isfinite(se) & (se > 0)
        w = np.where(ok, 1.0 / np.where(ok, se, 1.0) ** 2, 0.0)
        y = np.where(ok, obs, 0.0)
        n_obs = ok.sum(axis=1)
        # a side whose seen road is too narrow to give its slope (the road's
        # border close beyond the blind sector) tells no crest
        firm = np.where(ok, se, np.inf)
        both = (firm[:, OBS_HR] < np.inf) & (firm[:, OBS_HL] < np.inf) & \
            (firm[:, OBS_GR] <= g_firm) & (firm[:, OBS_GL] <= g_firm)
        self.both_sides = both
        wv = np.array([-tw, tw])

        def design(fn):
            """(R, 6, k) observation rows of a family from its f-rows function."""
            hr = fn(c_r)
            hl = fn(c_l)
            eps = 1e-4
            gr = (fn(np.minimum(c_r, e_r) + eps) - fn(np.minimum(c_r, e_r) - eps)) / (2 * eps)
            gl = (fn(np.maximum(c_l, e_l) + eps) - fn(np.maximum(c_l, e_l) - eps)) / (2 * eps)
            f_r = fn(np.full(R, wv[0]))
            f_l = fn(np.full(R, wv[1]))
            return np.stack([hr, gr, hl, gl, 0.5 * (f_r + f_l), (f_l - f_r) / (2 * tw)], axis=-2)

        fits = {}
        # plane
        A = design(_rows_plane)
        fits["plane"] = _wls(A, y, w) + (np.zeros(R),)
        # camber (both sides)
        A = design(lambda v: _rows_camber(v, e_r, e_l))
        fits["camber"] = _wls(A, y, w) + (np.zeros(R),)
        # crown: the crest's place on a grid across the blind sector
        best = None
        for g in np.linspace(0.0, 1.0, n_crest):
            vc = e_r + g * (e_l - e_r)
            A = design(lambda v, vc=vc: _rows_crown(v, vc))
            p_, cov, chi = _wls(A, y, w)
            if best is None:
                best = [p_, cov, chi, vc.copy()]
            else:
                m = chi < best[2]
                best[0][m], best[1][m], best[2][m], best[3][m] = p_[m], cov[m], chi[m], vc[m]
        fits["crown"] = tuple(best)
        k_par = dict(plane=2, camber=3, crown=4)
        chi = np.stack([fits[f][2] for f in FAMILIES], axis=1)
        dof = np.stack([n_obs - k_par[f] for f in FAMILIES], axis=1)
        lim = np.where(dof > 0, chdtri(np.maximum(dof, 1), 1.0 - p), np.inf)
        plane_ok = (n_obs >= 2) & (chi[:, 0] <= lim[:, 0])
        # with the road seen on one side only, a crowned shape is
        # considered where the plane does not fit what is known (the road
        # seen there and the wheels): else nothing tells a crest under the
        # vehicle and the plane serves, as the wheels and that side say
        curved = both | ((n_obs >= 4) & ~plane_ok)
        avail = np.stack([n_obs >= 2, curved, curved], axis=1) & np.isfinite(chi)
        adm = avail & (chi <= lim)
        none = ~adm.any(axis=1)
        red = np.where(dof > 0, chi / np.maximum(dof, 1), 1.0)
        best_red = np.min(np.where(avail, red, np.inf), axis=1)
        scale = np.where(none, np.maximum(best_red, 1.0), 1.0)
        adm = np.where(none[:, None], avail, adm)
        # every family's covariance at least as wide as its own misfit says
        self.scale = np.maximum(scale[:, None], np.where(avail, np.maximum(red, 1.0), 1.0))
        self.fits = fits
        self.admissible = adm
        self.chi2 = chi
        self.valid = avail[:, 0]

    def family(self, name, ri, v):
        """(h, se) of one family at rows ``ri`` and laterals ``v``."""
        p_, cov, _chi, vc = self.fits[name]
        k = FAMILIES.index(name)
        if name == "plane":
            g = _rows_plane(v)
        elif name == "camber":
            g = _rows_camber(v, self.e_r[ri], self.e_l[ri])
        else:
            g = _rows_crown(v, vc[ri])
        h = np.einsum("qk,qk->q", g, p_[ri])
        var = np.einsum("qk,qkl,ql->q", g, cov[ri], g) * self.scale[ri, k]
        return h, np.sqrt(np.maximum(var, 0.0))

    def at(self, ri, v):
        """Road height and its standard error at rows ``ri``, laterals ``v``:
        the highest admissible family, the spread of the admissible ones."""
        ri = np.asarray(ri, np.int64)
        v = np.asarray(v, float)
        hs, ses = [], []
        for k, name in enumerate(FAMILIES):
            h, s = self.family(name, ri, v)
            m = self.admissible[ri, k] & np.isfinite(h)
            hs.append(np.where(m, h, np.nan))
            ses.append(np.where(m, s, np.nan))
            if name == "crown":
                # the crest rounded over round_m either way: the road seen
                # beside the blind sector and the wheels tell it from a
                # sharp one no better than the body's bounce
                p_, _cov, _chi, vc = self.fits[name]
                r = self.round_m
                kink = p_[ri, 2] - p_[ri, 1]             # slope right of the crest - left of it
                d = np.abs(v - vc[ri])
                hs.append(hs[-1] - kink * np.maximum(r - d, 0.0) ** 2 / (4 * r))
                ses.append(ses[-1])
        H = np.stack(hs, axis=1)
        S = np.stack(ses, axis=1)
        with np.errstate(invalid="ignore"):
            hi = np.nanmax(np.where(np.isfinite(H), H, -np.inf), axis=1)
            lo = np.nanmin(np.where(np.isfinite(H), H, np.inf), axis=1)
        found = np.isfinite(hi)
        j = np.argmax(np.where(np.isfinite(H), H, -np.inf), axis=1)
        s_hi = S[np.arange(ri.size), j]
        h = np.where(found, hi, np.nan)
        se = np.where(found, np.sqrt(s_hi ** 2 + (0.5 * (hi - lo)) ** 2), np.nan)
        return h, se


def _wls(A, y, w, ridge: float = 1e-10):
    """Batched weighted least squares: A (R, n, k), y (R, n), w (R, n) ->
    (params (R, k), covariance (R, k, k), chi-square (R,)); NaN params where
    the observations do not fix them."""
    A = np.where(np.isfinite(A), A, 0.0)
    Aw = A * w[..., None]
    N = np.einsum("rnk,rnl->rkl", Aw, A)
    k = A.shape[-1]
    N = N + ridge * np.eye(k)
    b = np.einsum("rnk,rn->rk", Aw, y)
    # the observations must fix every parameter: a well-conditioned system
    cond_ok = np.linalg.cond(N) < 1e10
    R = A.shape[0]
    p_ = np.full((R, k), np.nan)
    cov = np.full((R, k, k), np.nan)
    chi = np.full(R, np.inf)
    if cond_ok.any():
        inv = np.linalg.inv(N[cond_ok])
        p_[cond_ok] = np.einsum("rkl,rl->rk", inv, b[cond_ok])
        cov[cond_ok] = inv
        res = y[cond_ok] - np.einsum("rnk,rk->rn", A[cond_ok], p_[cond_ok])
        chi[cond_ok] = np.sum(w[cond_ok] * res ** 2, axis=1)
    return p_, cov, chi
