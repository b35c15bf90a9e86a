"""Path coordinates: where a point lies relative to the vehicle's path.

Every point is described relative to the vehicle reference point's path
(the Trajectory): ``s`` the contract chainage of the cross-section (plane
perpendicular to the 3D path) through it (CONTRACT section 2); ``sh`` the
chainage of the *vertical* cross-section through it (plumb clearances, lane
membership and the road lookup use ``sh``: a point and the road straight
below it share ``sh`` exactly); ``v`` the lateral offset, left +; ``h`` the
height above the path's reference point at ``sh``.

Entry point: :class:`PathFrame` (with :func:`cloud_path_coords` /
:func:`flat_path_coords` for whole clouds).  The compiled per-point
projections (``_seek``, ``_ph_one``, ``_p3_one``, ``_node``, ``_tz``) are
shared with the overhead-point pass (:mod:`arcs.pipeline.overhead`).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from arcs.pipeline.types import SensorCloud, Trajectory

__all__ = ["PathFrame", "cloud_path_coords", "flat_path_coords"]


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
