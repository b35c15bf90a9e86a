"""The simulated world: road and structures, and the compiled geometry kernels.

One geometry serves the ray caster and every truth query, so the truth is
exactly the world the scanners saw.

Road
    A reference line, the *left border* (centre of the leftmost edge line),
    given by its plan heading ``theta(s)`` (from a piecewise-linear plan
    curvature, left positive) and its elevation ``zc(s)`` (from a
    piecewise-linear grade: a linear change of grade is a parabolic vertical
    curve, crest or sag).  ``s`` is the road's own plan coordinate along the
    reference line, metres.  A place on the road is ``(s, u)``: ``u`` is the
    offset to the right of the left border, measured in the plan normal to
    the reference line (the contract's "offset from the left border").  The
    road surface is ``z = zc(s) - cf(s) * u`` (``cf`` the crossfall, a slope,
    positive when the road falls to the right).  It extends without end
    across; beyond the shoulders it is verge.

    Scenes may add to that plane (the *extended* road, flagged by a road
    grid ``rg`` longer than 3): a crown ``k(s) (uc(s) - |u - uc(s)|)``
    (``k`` the crown's crossfall on both sides, ``uc`` its offset; 0 at
    the left border, so ``zc`` stays the border's elevation), wheel ruts
    ``-depth exp(-(u - c)^2 / 2 w^2)`` at fixed offsets ``c``, and verges
    rising beyond ``u_l`` (left) and ``u_r`` (right) by a slope.  ``rg`` =
    (s_first, ds, n, n_ruts, depth, w, u_l, slope_l, u_r, slope_r, c...);
    ``rd`` gains columns 8, 9: k and uc.

    The line is tabulated every ``ds`` metres (position, heading, elevation,
    grade, crossfall) and interpolated: cubic Hermite for position (with
    the heading as tangent) and elevation (with the grade as derivative),
    linear for heading, grade and crossfall.  The interpolant *is* the road.

Structures
    Each structure has its own straight local frame, anchored on the road
    reference line at road ``s0``: origin ``C(s0)``, axis ``T(s0)``
    (forward), right normal.  Local coordinates ``(xi, u)``; ``u`` agrees
    with the road's offset wherever the road under the structure is
    straight.  Heights are relative to a vertical reference: ``level``
    (constant, the road elevation ``zc(s0 + xi_mid)``) or ``road``
    (``zc(s0 + xi)``, a tunnel that descends and climbs with the road).

    A structure is a set of *slabs*: ``xi in [xa, xb]``, ``u in [ua, ub]``,
    bottom ``zref(xi) + h0 + a_xi (xi - xa) + a_u (u - ua)``, top = bottom +
    thickness (``inf`` for rock or a deck that never ends upwards).  A slab
    is *overhead* when it hangs above the road (beams, poles, decks,
    ceilings, sign panels) and not overhead when it stands on the ground
    (walls, columns, piers); only overhead slabs count for clearance.  The
    underside at a plan point is the lowest bottom of the overhead slabs
    whose closed rectangle contains it.

All kernels are numba-compiled and vectorised over beams / points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

__all__ = ["World", "FACE_NAMES", "HIT_NONE", "HIT_ROAD"]

HIT_NONE = -1
HIT_ROAD = -2     # hit index for the road surface (slabs are 0..K-1)
FACE_NAMES = ("front", "back", "left", "right", "bottom", "top", "road")
_NEWTON = 4


# ---------------------------------------------------------------------------
# Road interpolation (compiled)
# ---------------------------------------------------------------------------

@numba.njit(cache=True, nogil=True, inline="always")
def _segment(s, rg):
    """The table segment ``i`` holding ``s`` and the fraction ``t`` along it
    (``rg`` = (s_first, ds, n); the end segments extend beyond the table)."""
    f = (s - rg[0]) / rg[1]
    i = int(math.floor(f))
    if i < 0:
        i = 0
    elif i > int(rg[2]) - 2:
        i = int(rg[2]) - 2
    return i, f - i


@numba.njit(cache=True, nogil=True, inline="always")
def _road_at(s, rg, rd):
    """Interpolate the road at ``s``: (x, y, theta, zc, grade, cf, kappa).

    ``rg`` = (s_first, ds, n); ``rd`` (n, 8): x, y, theta, zc, grade, cf,
    cos theta, sin theta.
    Beyond the table the end segment is extrapolated (linearly in theta).
    """
    i, t = _segment(s, rg)
    h = rg[1]
    x0, y0, th0, z0, g0, c0 = rd[i, 0], rd[i, 1], rd[i, 2], rd[i, 3], rd[i, 4], rd[i, 5]
    x1, y1, th1, z1, g1, c1 = (rd[i + 1, 0], rd[i + 1, 1], rd[i + 1, 2], rd[i + 1, 3],
                               rd[i + 1, 4], rd[i + 1, 5])
    t2 = t * t
    t3 = t2 * t
    h00 = 2 * t3 - 3 * t2 + 1
    h10 = t3 - 2 * t2 + t
    h01 = -2 * t3 + 3 * t2
    h11 = t3 - t2
    x = h00 * x0 + h10 * h * rd[i, 6] + h01 * x1 + h11 * h * rd[i + 1, 6]
    y = h00 * y0 + h10 * h * rd[i, 7] + h01 * y1 + h11 * h * rd[i + 1, 7]
    z = h00 * z0 + h10 * h * g0 + h01 * z1 + h11 * h * g1
    th = th0 + t * (th1 - th0)
    g = g0 + t * (g1 - g0)
    c = c0 + t * (c1 - c0)
    kap = (th1 - th0) / h
    return x, y, th, z, g, c, kap


@numba.njit(cache=True, nogil=True, inline="always")
def _extra_at(s, u, rg, rd):
    """Crown, ruts and verges of an extended road at (s, u): the height
    added to ``zc - cf u`` and its derivative across (0, 0 for a plane)."""
    if rg.shape[0] <= 3:
        return 0.0, 0.0
    i, t = _segment(s, rg)
    k = rd[i, 8] + t * (rd[i + 1, 8] - rd[i, 8])
    uc = rd[i, 9] + t * (rd[i + 1, 9] - rd[i, 9])
    dz = 0.0
    dd = 0.0
    if k != 0.0:
        if u < uc:
            dz += k * u
            dd += k
        else:
            dz += k * (2.0 * uc - u)
            dd -= k
    nr = int(rg[3])
    if nr > 0 and rg[4] != 0.0:
        w = rg[5]
        for q in range(nr):
            x = (u - rg[10 + q]) / w
            e = rg[4] * math.exp(-0.5 * x * x)
            dz -= e
            dd += e * x / w
    if u < rg[6]:
        dz += rg[7] * (rg[6] - u)
        dd -= rg[7]
    elif u > rg[8]:
        dz += rg[9] * (u - rg[8])
        dd += rg[9]
    return dz, dd


@numba.njit(cache=True, nogil=True)
def _to_road(px, py, s_guess, rg, rd):
    """Plan point -> road (s, u): Newton on (p - C(s)) . T(s) = 0."""
    s = s_guess
    u = 0.0
    for _ in range(_NEWTON + 2):
        x, y, th, z, g, c, kap = _road_at(s, rg, rd)
        ct, st = math.cos(th), math.sin(th)
        dx, dy = px - x, py - y
        along = dx * ct + dy * st
        u = dx * st - dy * ct          # right normal = (sin th, -cos th)
        den = 1.0 + u * kap
        if den < 0.2:
            den = 0.2
        s += along / den
        if abs(along) < 1e-10:
            break
    return s, u


@numba.njit(cache=True, nogil=True)
def _road_z_plan(px, py, s_guess, rg, rd):
    """Road surface elevation under a plan point; returns (z, s, u)."""
    s, u = _to_road(px, py, s_guess, rg, rd)
    x, y, th, zc, g, c, kap = _road_at(s, rg, rd)
    z = zc - c * u
    if rg.shape[0] > 3:
        z += _extra_at(s, u, rg, rd)[0]
    return z, s, u


@numba.njit(cache=True, nogil=True, inline="always")
def _zc_at(s, rg, rd):
    """Road reference elevation and grade at s (the z part of _road_at)."""
    i, t = _segment(s, rg)
    ds = rg[1]
    t2 = t * t
    t3 = t2 * t
    z = ((2 * t3 - 3 * t2 + 1) * rd[i, 3] + (t3 - 2 * t2 + t) * ds * rd[i, 4]
         + (-2 * t3 + 3 * t2) * rd[i + 1, 3] + (t3 - t2) * ds * rd[i + 1, 4])
    return z, rd[i, 4] + t * (rd[i + 1, 4] - rd[i, 4])


@numba.njit(cache=True, nogil=True, inline="always")
def _zref(j, xi, st_f, rg, rd):
    """Vertical reference of structure j at local xi."""
    if st_f[j, 5] > 0.5:             # road-following
        return _zc_at(st_f[j, 0] + xi, rg, rd)
    return st_f[j, 6], 0.0


# structure table st_f (J, 9): s0, ox, oy, tx, ty, road_mode, z_level, reach, cull margin (skew)
# slab table sl_f (K, 10): xa, xb, ua, ub, h0, a_xi, a_u, thickness, overhead, struct

@numba.njit(cache=True, nogil=True)
def _bottom_full(k, j, xi, u, st_f, sl_f, rg, rd):
    zr, g = _zref(j, xi, st_f, rg, rd)
    return zr + sl_f[k, 4] + sl_f[k, 5] * (xi - sl_f[k, 0]) + sl_f[k, 6] * (u - sl_f[k, 2])


@numba.njit(cache=True, nogil=True)
def _underside_full(px, py, st_f, sl_f, rg, rd):
    best = np.inf
    bk = -1
    for k in range(sl_f.shape[0]):
        if sl_f[k, 8] < 0.5:
            continue
        j = int(sl_f[k, 9])
        dx, dy = px - st_f[j, 1], py - st_f[j, 2]
        xi = dx * st_f[j, 3] + dy * st_f[j, 4]
        u = dx * st_f[j, 4] - dy * st_f[j, 3]
        if xi < sl_f[k, 0] or xi > sl_f[k, 1] or u < sl_f[k, 2] or u > sl_f[k, 3]:
            continue
        b = _bottom_full(k, j, xi, u, st_f, sl_f, rg, rd)
        if b < best:
            best = b
            bk = k
    return best, bk


@numba.njit(cache=True, parallel=True)
def _underside_many(px, py, st_f, sl_f, rg, rd):
    n = px.shape[0]
    z = np.empty(n)
    kk = np.empty(n, np.int64)
    for i in numba.prange(n):
        z[i], kk[i] = _underside_full(px[i], py[i], st_f, sl_f, rg, rd)
    return z, kk


@numba.njit(cache=True, parallel=True)
def _road_many(px, py, s_guess, rg, rd):
    n = px.shape[0]
    z = np.empty(n)
    s = np.empty(n)
    u = np.empty(n)
    for i in numba.prange(n):
        z[i], s[i], u[i] = _road_z_plan(px[i], py[i], s_guess[i], rg, rd)
    return z, s, u


@numba.njit(cache=True, parallel=True)
def _road_xy_many(s, u, rg, rd):
    """Road (s, u) -> plan x, y and surface z."""
    n = s.shape[0]
    out = np.empty((n, 3))
    for i in numba.prange(n):
        x, y, th, zc, g, c, kap = _road_at(s[i], rg, rd)
        out[i, 0] = x + u[i] * math.sin(th)
        out[i, 1] = y - u[i] * math.cos(th)
        out[i, 2] = zc - c * u[i]
        if rg.shape[0] > 3:
            out[i, 2] += _extra_at(s[i], u[i], rg, rd)[0]
    return out


@numba.njit(cache=True, parallel=True)
def _extra_many(s, u, rg, rd):
    """Crown/rut/verge height and its derivative across at road (s, u)."""
    n = s.shape[0]
    out = np.zeros((n, 2))
    for i in numba.prange(n):
        out[i, 0], out[i, 1] = _extra_at(s[i], u[i], rg, rd)
    return out


# ---------------------------------------------------------------------------
# Ray casting (compiled)
# ---------------------------------------------------------------------------

@numba.njit(cache=True, nogil=True)
def _cast_road(ox, oy, oz, dx, dy, dz, s_o, lmax, rg, rd):
    """First crossing of the ray with the road surface within [0, lmax]."""
    x, y, th, zc, gr, c, kap = _road_at(s_o, rg, rd)
    ct, st = math.cos(th), math.sin(th)
    # slope of g(l) = z(l) - road(l) from the local road plane (``s_o`` is
    # already the road s of the origin): rays that climb faster than the road
    # never meet it
    dT = dx * ct + dy * st
    dR = dx * st - dy * ct
    slope = dz - (gr * dT - c * dR)
    if slope >= -1e-9:
        return np.inf, s_o, 0.0
    zr, s, u = _road_z_plan(ox, oy, s_o, rg, rd)
    g0 = oz - zr
    if g0 <= 0.0:
        return np.inf, s, u
    lam = -g0 / slope
    if lam > 1.2 * lmax + 1.0:
        return np.inf, s, u
    ext = rg.shape[0] > 3
    for _ in range(_NEWTON + 2 + (6 if ext else 0)):
        px, py, pz = ox + lam * dx, oy + lam * dy, oz + lam * dz
        zr, s, u = _road_z_plan(px, py, s, rg, rd)
        g = pz - zr
        if ext:
            # the slope of the road under the ray where it is now (a crown
            # or a rut changes it across the road)
            x, y, th, zc, gr, c, kap = _road_at(s, rg, rd)
            ct, st = math.cos(th), math.sin(th)
            dd = _extra_at(s, u, rg, rd)[1]
            sl = dz - (gr * (dx * ct + dy * st) + (dd - c) * (dx * st - dy * ct))
            if sl < -1e-3:
                slope = sl
        lam -= g / slope
        if abs(g) < 1e-10:
            break
    return lam, s, u


@numba.njit(cache=True, nogil=True)
def _cast_slabs(ox, oy, oz, dx, dy, dz, s_o, lbest, st_f, sl_f, rg, rd):
    """First entry of the ray into any slab before ``lbest``: (lam, slab, face)."""
    best = lbest
    bk = -1
    bf = -1
    # a ray cannot leave the scanner's range; the road s of a point within
    # reach differs from the origin's by at most about the reach
    reach = lbest + 1.0
    for k in range(sl_f.shape[0]):
        j = int(sl_f[k, 9])
        # cull by road s: the structure frame spans s0 + [xa, xb]
        s0 = st_f[j, 0]
        # st_f[j, 8]: how far a skewed frame's rectangles reach along the road beyond xa, xb
        if s_o < s0 + sl_f[k, 0] - reach - st_f[j, 8] or s_o > s0 + sl_f[k, 1] + reach + st_f[j, 8]:
            continue
        tx, ty = st_f[j, 3], st_f[j, 4]
        rx, ry = ox - st_f[j, 1], oy - st_f[j, 2]
        xo = rx * tx + ry * ty
        uo = rx * ty - ry * tx
        dxi = dx * tx + dy * ty
        du = dx * ty - dy * tx
        lo = 0.0
        hi = best
        face = -1
        # xi slab
        if abs(dxi) < 1e-12:
            if xo < sl_f[k, 0] or xo > sl_f[k, 1]:
                continue
        else:
            l1 = (sl_f[k, 0] - xo) / dxi
            l2 = (sl_f[k, 1] - xo) / dxi
            if l1 < l2:
                f_in = 0
            else:
                l1, l2 = l2, l1
                f_in = 1
            if l1 > lo:
                lo = l1
                face = f_in
            if l2 < hi:
                hi = l2
        if lo > hi:
            continue
        # u slab
        if abs(du) < 1e-12:
            if uo < sl_f[k, 2] or uo > sl_f[k, 3]:
                continue
        else:
            l1 = (sl_f[k, 2] - uo) / du
            l2 = (sl_f[k, 3] - uo) / du
            if l1 < l2:
                f_in = 2
            else:
                l1, l2 = l2, l1
                f_in = 3
            if l1 > lo:
                lo = l1
                face = f_in
            if l2 < hi:
                hi = l2
        if lo > hi:
            continue
        # bottom: gb(l) = z(l) - bottom(xi(l), u(l)) >= 0
        lm = 0.5 * (lo + hi)
        xim = xo + lm * dxi
        zr, gr = _zref(j, xim, st_f, rg, rd)
        sb = dz - (gr + sl_f[k, 5]) * dxi - sl_f[k, 6] * du
        gbm = (oz + lm * dz) - (zr + sl_f[k, 4] + sl_f[k, 5] * (xim - sl_f[k, 0])
                                + sl_f[k, 6] * (uo + lm * du - sl_f[k, 2]))
        thick = sl_f[k, 7]
        if abs(sb) < 1e-12:
            if gbm < 0.0:
                continue
            if thick < 1e30 and gbm > thick:
                continue
            lb = -np.inf
        else:
            lb = lm - gbm / sb
            # exact root for road-following references (z_ref is not linear)
            if st_f[j, 5] > 0.5 and abs(sb) > 1e-4 and lo - 1.0 < lb < hi + 1.0:
                for _ in range(3):
                    xi = xo + lb * dxi
                    zr, gr = _zref(j, xi, st_f, rg, rd)
                    g = (oz + lb * dz) - (zr + sl_f[k, 4] + sl_f[k, 5] * (xi - sl_f[k, 0])
                                          + sl_f[k, 6] * (uo + lb * du - sl_f[k, 2]))
                    lb -= g / sb
            if sb > 0:
                if lb > lo:
                    lo = lb
                    face = 4
            else:
                if lb < hi:
                    hi = lb
            if thick < 1e30:
                lt = lb + thick / sb
                if sb < 0:          # going down: enters through the top
                    if lt > lo:
                        lo = lt
                        face = 5
                else:
                    if lt < hi:
                        hi = lt
        if lo > hi or face < 0:
            continue
        # the entry point must be inside the slab vertically (exact check:
        # the linearisation above can be poor for rays grazing the bottom)
        xi_e = xo + lo * dxi
        zr, gr = _zref(j, xi_e, st_f, rg, rd)
        g_e = (oz + lo * dz) - (zr + sl_f[k, 4] + sl_f[k, 5] * (xi_e - sl_f[k, 0])
                                + sl_f[k, 6] * (uo + lo * du - sl_f[k, 2]))
        if g_e < -1e-6 or (thick < 1e30 and g_e > thick + 1e-6):
            continue
        if lo < best:
            best = lo
            bk = k
            bf = face
    return best, bk, bf


@numba.njit(cache=True, nogil=True, inline="always")
def _rot(r, p, y):
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    m = np.empty((3, 3))
    m[0, 0] = cy * cp
    m[0, 1] = cy * sp * sr - sy * cr
    m[0, 2] = cy * sp * cr + sy * sr
    m[1, 0] = sy * cp
    m[1, 1] = sy * sp * sr + cy * cr
    m[1, 2] = sy * sp * cr - cy * sr
    m[2, 0] = -sp
    m[2, 1] = cp * sr
    m[2, 2] = cp * cr
    return m


@numba.njit(cache=True, nogil=True)
def _sensor_ray(t, phi, lever, rvs, tr_g, tr_d):
    """Sensor origin and beam direction (world) at host time t for angle phi.

    ``tr_g`` = (t_first, dt, n); ``tr_d`` (n, 7): x, y, z, roll, pitch,
    yaw (unwrapped), road s of the vehicle; linear interpolation.
    """
    f = (t - tr_g[0]) / tr_g[1]
    i = int(math.floor(f))
    n = int(tr_g[2])
    if i < 0:
        i = 0
    elif i > n - 2:
        i = n - 2
    a = f - i
    v = np.empty(7)
    for c in range(7):
        v[c] = tr_d[i, c] + a * (tr_d[i + 1, c] - tr_d[i, c])
    R = _rot(v[3], v[4], v[5])
    o = np.empty(3)
    d = np.empty(3)
    bx, by = math.cos(phi), math.sin(phi)
    ds_ = np.empty(3)
    for r_ in range(3):
        ds_[r_] = rvs[r_, 0] * bx + rvs[r_, 1] * by
    for r_ in range(3):
        o[r_] = v[r_] + R[r_, 0] * lever[0] + R[r_, 1] * lever[1] + R[r_, 2] * lever[2]
        d[r_] = R[r_, 0] * ds_[0] + R[r_, 1] * ds_[1] + R[r_, 2] * ds_[2]
    return o, d, v[6]


@numba.njit(cache=True, nogil=True)
def _cast_one(t, phi, lever, rvs, tr_g, tr_d, lmax, st_f, sl_f, rg, rd):
    o, d, s_v = _sensor_ray(t, phi, lever, rvs, tr_g, tr_d)
    s_o, u_o = _to_road(o[0], o[1], s_v, rg, rd)
    lr, sr, ur = _cast_road(o[0], o[1], o[2], d[0], d[1], d[2], s_o, lmax, rg, rd)
    lam, k, face = _cast_slabs(o[0], o[1], o[2], d[0], d[1], d[2], s_o, min(lr, 1.5 * lmax + 2.0),
                               st_f, sl_f, rg, rd)
    if k < 0:
        if lr < np.inf:
            return lr, HIT_ROAD, 6, o, d, sr, ur, s_o
        return np.inf, HIT_NONE, -1, o, d, s_o, u_o, s_o
    return lam, k, face, o, d, 0.0, 0.0, s_o


@numba.njit(cache=True, parallel=True)
def _cast_scans(t0, dt_beam, phi, lever, rvs, tr_g, tr_d, lmax, st_f, sl_f, rg, rd):
    """Cast every beam of S scans (B beams each).

    Returns range (S, B) (inf: nothing within reach), hit (S, B) int32
    (slab index, HIT_ROAD or HIT_NONE), face (S, B) int8, xyz (S, B, 3)
    world hit point (NaN when none), su (S, B, 2) road (s, u) of the hit
    point, cosinc (S, B) |cos| of the incidence angle.
    """
    S = t0.shape[0]
    B = phi.shape[0]
    rng = np.empty((S, B))
    hit = np.empty((S, B), np.int32)
    face = np.empty((S, B), np.int8)
    xyz = np.empty((S, B, 3))
    su = np.empty((S, B, 2))
    cosi = np.empty((S, B), np.float32)
    for q in numba.prange(S * B):
        i = q // B
        b = q - i * B
        t = t0[i] + dt_beam[b]
        lam, k, f, o, d, sr, ur, s_o = _cast_one(t, phi[b], lever, rvs, tr_g, tr_d, lmax,
                                                 st_f, sl_f, rg, rd)
        rng[i, b] = lam
        hit[i, b] = k
        face[i, b] = f
        if k == HIT_NONE:
            for c in range(3):
                xyz[i, b, c] = np.nan
            su[i, b, 0] = np.nan
            su[i, b, 1] = np.nan
            cosi[i, b] = 0.0
            continue
        px, py, pz = o[0] + lam * d[0], o[1] + lam * d[1], o[2] + lam * d[2]
        xyz[i, b, 0] = px
        xyz[i, b, 1] = py
        xyz[i, b, 2] = pz
        if k == HIT_ROAD:
            su[i, b, 0] = sr
            su[i, b, 1] = ur
            x, y, th, zc, g, c, kap = _road_at(sr, rg, rd)
            # road normal ~ (-grad z, 1) normalised
            if rg.shape[0] > 3:
                c = c - _extra_at(sr, ur, rg, rd)[1]
            gx = g * math.cos(th) - c * math.sin(th)
            gy = g * math.sin(th) + c * math.cos(th)
            nn = math.sqrt(gx * gx + gy * gy + 1.0)
            cosi[i, b] = abs(-gx * d[0] - gy * d[1] + d[2]) / nn
        else:
            s_h, u_h = _to_road(px, py, s_o, rg, rd)
            su[i, b, 0] = s_h
            su[i, b, 1] = u_h
            j = int(sl_f[k, 9])
            tx, ty = st_f[j, 3], st_f[j, 4]
            if f == 0 or f == 1:
                cosi[i, b] = abs(d[0] * tx + d[1] * ty)
            elif f == 2 or f == 3:
                cosi[i, b] = abs(d[0] * ty - d[1] * tx)
            else:
                cosi[i, b] = abs(d[2])
    return rng, hit, face, xyz, su, cosi


@numba.njit(cache=True, parallel=True)
def _cast_rays(t, phi, lever, rvs, tr_g, tr_d, lmax, st_f, sl_f, rg, rd):
    """Cast single rays (t[n], phi[n]): range and hit slab (for mixed-pixel
    edge search)."""
    n = t.shape[0]
    rng = np.empty(n)
    hit = np.empty(n, np.int64)
    face = np.empty(n, np.int64)
    for q in numba.prange(n):
        lam, k, f, o, d, sr, ur, s_o = _cast_one(t[q], phi[q], lever, rvs, tr_g, tr_d, lmax,
                                                 st_f, sl_f, rg, rd)
        rng[q] = lam
        hit[q] = k
        face[q] = f
    return rng, hit, face


# ---------------------------------------------------------------------------
# Python side
# ---------------------------------------------------------------------------

@dataclass
class Slab:
    """One slab of a structure (see module docstring); lengths in metres."""

    xa: float
    xb: float
    ua: float
    ub: float
    h0: float
    a_xi: float = 0.0
    a_u: float = 0.0
    thickness: float = math.inf
    overhead: bool = True
    material: str = "concrete"
    part: str = ""


@dataclass
class Structure:
    """A structure: kind, name, anchor ``s0`` on the road, vertical mode, slabs."""

    id: int
    kind: str
    name: str
    s0: float
    road_mode: bool
    slabs: list
    posted_m: float | None = None
    z_level: float = 0.0
    skew_deg: float = 0.0           # the frame's axis turned from the road's tangent (left positive)
    cull_m: float = 0.0             # how far its rectangles reach along the road beyond xa, xb
    extent: tuple | None = None     # skewed: road s - s0 of its overhead part over the road

    def along(self) -> tuple[float, float] | None:
        """Road s - s0 from, to of the overhead part (None: nothing overhead).
        A skewed structure's rectangles cross the road obliquely: their
        extent over the road is wider than xa, xb."""
        ov = [sl for sl in self.slabs if sl.overhead]
        if not ov:
            return None
        xa, xb = min(sl.xa for sl in ov), max(sl.xb for sl in ov)
        if self.skew_deg and self.extent is not None:
            return min(xa, self.extent[0]), max(xb, self.extent[1])
        return xa, xb


class World:
    """Road + structures with vectorised geometry queries (world frame).

    The world frame is ENU with an arbitrary origin (the road's reference
    line starts at ``road.start_xyz``); the survey frame is this frame
    translated (see :mod:`arcs.sim.truth`).
    """

    def __init__(self, road, structures, reach_m: float = 25.0):
        self.road = road
        self.structures = structures
        self.rg, self.rd = road.table()
        st = np.zeros((max(len(structures), 1), 9))
        slabs = []
        self.slab_struct = []
        self.slab_material = []
        self.slab_part = []
        self.slab_overhead = []
        for j, s in enumerate(structures):
            x, y, th, zc, g, c, kap = _road_at(s.s0, self.rg, self.rd)
            if not s.road_mode:
                xs = [sl.xa for sl in s.slabs] + [sl.xb for sl in s.slabs]
                xm = 0.5 * (min(xs) + max(xs))
                s.z_level = float(_road_at(s.s0 + xm, self.rg, self.rd)[3])
            th = th + math.radians(s.skew_deg)
            st[j] = (s.s0, x, y, math.cos(th), math.sin(th), 1.0 if s.road_mode else 0.0,
                     s.z_level, reach_m, s.cull_m)
            for sl in s.slabs:
                slabs.append((sl.xa, sl.xb, sl.ua, sl.ub, sl.h0, sl.a_xi, sl.a_u,
                              sl.thickness if math.isfinite(sl.thickness) else 1e300,
                              1.0 if sl.overhead else 0.0, float(j)))
                self.slab_struct.append(j)
                self.slab_material.append(sl.material)
                self.slab_part.append(sl.part)
                self.slab_overhead.append(sl.overhead)
        self.st_f = st
        self.sl_f = np.asarray(slabs, np.float64).reshape(-1, 10)
        self.slab_struct = np.asarray(self.slab_struct, np.int64)
        self.slab_overhead = np.asarray(self.slab_overhead, bool)

    # --- queries (world frame) -------------------------------------------
    def to_road(self, x, y, s_guess=None):
        """World plan points -> road (s, u) and surface z.  Arrays (n,)."""
        x = np.ascontiguousarray(x, np.float64).ravel()
        y = np.ascontiguousarray(y, np.float64).ravel()
        if s_guess is None:
            s_guess = self.road.guess_s(x, y)
        s_guess = np.ascontiguousarray(np.broadcast_to(s_guess, x.shape), np.float64)
        z, s, u = _road_many(x, y, s_guess, self.rg, self.rd)
        return s, u, z

    def road_extra(self, s, u):
        """(n, 2): crown/rut/verge height added to the road plane at road
        (s, u), and its derivative across (zeros for a plane road)."""
        s = np.ascontiguousarray(s, np.float64).ravel()
        u = np.ascontiguousarray(np.broadcast_to(u, s.shape), np.float64).ravel()
        if self.rg.shape[0] <= 3:
            return np.zeros((s.size, 2))
        return _extra_many(s, u, self.rg, self.rd)

    def road_point(self, s, u):
        """Road (s, u) -> world (n, 3) on the road surface."""
        s = np.ascontiguousarray(s, np.float64).ravel()
        u = np.ascontiguousarray(np.broadcast_to(u, s.shape), np.float64).ravel()
        return _road_xy_many(s, u, self.rg, self.rd)

    def underside(self, x, y):
        """Lowest overhead surface above world plan points: (z, slab) (inf, -1 where none)."""
        x = np.ascontiguousarray(x, np.float64).ravel()
        y = np.ascontiguousarray(y, np.float64).ravel()
        return _underside_many(x, y, self.st_f, self.sl_f, self.rg, self.rd)

    def local(self, j, x, y):
        """World plan points -> structure j local (xi, u)."""
        st = self.st_f[j]
        dx, dy = np.asarray(x) - st[1], np.asarray(y) - st[2]
        return dx * st[3] + dy * st[4], dx * st[4] - dy * st[3]

    def from_local(self, j, xi, u):
        st = self.st_f[j]
        xi, u = np.asarray(xi, float), np.asarray(u, float)
        return st[1] + xi * st[3] + u * st[4], st[2] + xi * st[4] - u * st[3]

    def cast_scans(self, t0, dt_beam, phi, lever, rvs, traj_grid, traj_data, lmax):
        return _cast_scans(np.ascontiguousarray(t0, np.float64), np.ascontiguousarray(dt_beam),
                           np.ascontiguousarray(phi), np.ascontiguousarray(lever, np.float64),
                           np.ascontiguousarray(rvs, np.float64), traj_grid, traj_data,
                           float(lmax), self.st_f, self.sl_f, self.rg, self.rd)

    def cast_rays(self, t, phi, lever, rvs, traj_grid, traj_data, lmax):
        return _cast_rays(np.ascontiguousarray(t, np.float64), np.ascontiguousarray(phi, np.float64),
                          np.ascontiguousarray(lever, np.float64), np.ascontiguousarray(rvs, np.float64),
                          traj_grid, traj_data, float(lmax), self.st_f, self.sl_f, self.rg, self.rd)
