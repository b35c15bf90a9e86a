"""Overhead structures along the drive.

A structure is a stretch of chainage with overhead points above the road
(inside the road borders, between ``h_min_m`` and the clearance search
height ``h_max_m`` above the road surface).  Occupied chainage bins are
joined into runs; runs closer than ``merge_gap_m`` are one structure (the
joints of a bridge deck, light openings in a tunnel roof).  A bin right at
either end of a run holding a pair of points is the structure's edge (the
bottom of a sign panel cut by two beams of one scan), a lone echo is not.
The kind follows from the length along the drive and the height:

- ``tunnel``  long (>= ``tunnel_min_m``),
- ``bridge``  a deck (>= ``bridge_min_m``),
- ``barrier`` short and low (an over-height protection barrier, APB, hangs
  at the posted clearance of the tunnel behind it: lower than ``barrier_max_m``),
- ``overhead`` short and high (sign gantry, cables, pipes).
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["find_structures", "find_structures_binned", "Occupancy", "DEFAULTS"]

DEFAULTS = dict(
    bin_m=0.25,          # chainage bin of the occupancy
    min_pts_bin=3,       # points in a bin to call it occupied (not a stray echo)
    min_pts_edge=2,      # ... or this many in the bin right at either end of occupied ones
    merge_gap_m=3.0,     # shorter gaps are joints inside one structure
    min_pts=15,          # a structure needs at least this many points
    tunnel_min_m=40.0,
    bridge_min_m=4.0,
    barrier_max_m=4.9,
    arch_m=0.35,         # underside rising this much from the sides to the middle: a vault
)


class Occupancy:
    """Where overhead points lie along the drive, binned: what
    :func:`find_structures` needs, accumulated chunk by chunk so that the
    points themselves need not be held.

    Per chainage bin (``bin_m``) of the points above the road: count,
    lowest and highest chainage, lowest raw height; per (chainage bin,
    0.5 m lateral bin) of the points for the vault test: count and lowest
    raw height.
    """

    def __init__(self, bin_m: float = DEFAULTS["bin_m"], v_bin_m: float = 0.5):
        self.bin_m = float(bin_m)
        self.v_bin_m = float(v_bin_m)
        self._road = []      # (bin, count, smin, smax, hmin) per add
        self._wide = []      # (bin, vbin, count, hmin) per add

    def add(self, s, h, v=None, *, wide=None):
        """Add points above the road ``(s, h)`` (lateral ``v``), and the
        points for the vault test ``wide = (s, v, h)`` (default: the same)."""
        s = np.asarray(s, float)
        h = np.asarray(h, float)
        if s.size:
            b = np.floor(s / self.bin_m).astype(np.int64)
            b0 = int(b.min())
            i = b - b0
            n = int(i.max()) + 1
            cnt = np.bincount(i, minlength=n)
            smin = np.full(n, np.inf)
            smax = np.full(n, -np.inf)
            hmin = np.full(n, np.inf)
            np.minimum.at(smin, i, s)
            np.maximum.at(smax, i, s)
            np.minimum.at(hmin, i, h)
            nz = np.flatnonzero(cnt)
            self._road.append((nz + b0, cnt[nz], smin[nz], smax[nz], hmin[nz]))
        if wide is None and v is not None:
            wide = (s, v, h)
        if wide is not None:
            ws, wv, wh = (np.asarray(x, float) for x in wide)
            if ws.size:
                b = np.floor(ws / self.bin_m).astype(np.int64)
                c = np.floor(wv / self.v_bin_m).astype(np.int64)
                b0, c0 = int(b.min()), int(c.min())
                nc = int(c.max()) - c0 + 1
                key = (b - b0) * nc + (c - c0)
                n = int(key.max()) + 1
                cnt = np.bincount(key, minlength=n)
                hmin = np.full(n, np.inf)
                np.minimum.at(hmin, key, wh)
                nz = np.flatnonzero(cnt)
                self._wide.append((nz // nc + b0, nz % nc + c0, cnt[nz], hmin[nz]))

    def add_points(self, s, h, v, inroad, ds=None) -> None:
        """:meth:`add` for points of which those with ``inroad`` lie above
        the road and all count for the vault test: one compiled pass, no
        copies.  With ``ds`` the chainages are ``s + ds``."""
        s = np.ascontiguousarray(s, float)
        if s.size == 0:
            return
        ds = np.zeros(0) if ds is None else np.ascontiguousarray(ds)
        road, wide = _occupancy_kernel(s, ds, np.ascontiguousarray(h), np.ascontiguousarray(v),
                                       np.ascontiguousarray(inroad, bool), self.bin_m, self.v_bin_m)
        if road[0].size:
            self._road.append(road)
        if wide[0].size:
            self._wide.append(wide)

    def road_bins(self):
        """(bin, count, smin, smax, hmin) merged over every add, by bin."""
        if not self._road:
            z = np.zeros(0)
            return np.zeros(0, np.int64), np.zeros(0, np.int64), z, z, z
        b, cnt, smin, smax, hmin = (np.concatenate(x) for x in zip(*self._road, strict=True))
        u, inv = np.unique(b, return_inverse=True)
        out_c = np.bincount(inv, weights=cnt, minlength=u.size).astype(np.int64)
        out_lo = np.full(u.size, np.inf)
        out_hi = np.full(u.size, -np.inf)
        out_h = np.full(u.size, np.inf)
        np.minimum.at(out_lo, inv, smin)
        np.maximum.at(out_hi, inv, smax)
        np.minimum.at(out_h, inv, hmin)
        self._road = [(u, out_c, out_lo, out_hi, out_h)]
        return u, out_c, out_lo, out_hi, out_h

    def wide_cells(self):
        """(bin, vbin, count, hmin) merged over every add."""
        if not self._wide:
            z = np.zeros(0, np.int64)
            return z, z, z, np.zeros(0)
        b, c, cnt, hmin = (np.concatenate(x) for x in zip(*self._wide, strict=True))
        key = np.stack([b, c], axis=1)
        u, inv = np.unique(key, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        out_c = np.bincount(inv, weights=cnt, minlength=len(u)).astype(np.int64)
        out_h = np.full(len(u), np.inf)
        np.minimum.at(out_h, inv, hmin)
        self._wide = [(u[:, 0], u[:, 1], out_c, out_h)]
        return u[:, 0], u[:, 1], out_c, out_h


@njit(cache=True)
def _occupancy_kernel(s_base, ds, h, v, inroad, bin_m, v_bin_m):
    """Occupancy.add's bins of one record in one pass: ((bin, count, smin,
    smax, hmin) of the in-road points, (bin, vbin, count, hmin) of all);
    chainage s_base + ds (ds may be empty: s_base)."""
    n = s_base.size
    has_ds = ds.size == n
    s = np.empty(n)
    for i in range(n):
        s[i] = s_base[i] + ds[i] if has_ds else s_base[i]
    b_lo = np.inf
    b_hi = -np.inf
    c_lo = np.inf
    c_hi = -np.inf
    for i in range(n):
        b = np.floor(s[i] / bin_m)
        c = np.floor(v[i] / v_bin_m)
        b_lo = min(b_lo, b)
        b_hi = max(b_hi, b)
        c_lo = min(c_lo, c)
        c_hi = max(c_hi, c)
    nb = int(b_hi - b_lo) + 1
    nc = int(c_hi - c_lo) + 1
    cnt = np.zeros(nb, np.int64)
    smin = np.full(nb, np.inf)
    smax = np.full(nb, -np.inf)
    hmin = np.full(nb, np.inf)
    wcnt = np.zeros(nb * nc, np.int64)
    wmin = np.full(nb * nc, np.inf)
    for i in range(n):
        b = int(np.floor(s[i] / bin_m) - b_lo)
        c = int(np.floor(v[i] / v_bin_m) - c_lo)
        k = b * nc + c
        wcnt[k] += 1
        wmin[k] = min(wmin[k], h[i])
        if inroad[i]:
            cnt[b] += 1
            smin[b] = min(smin[b], s[i])
            smax[b] = max(smax[b], s[i])
            hmin[b] = min(hmin[b], h[i])
    nz = np.flatnonzero(cnt)
    wz = np.flatnonzero(wcnt)
    b0 = np.int64(b_lo)
    c0 = np.int64(c_lo)
    road = (nz + b0, cnt[nz], smin[nz], smax[nz], hmin[nz])
    wide = (wz // nc + b0, wz % nc + c0, wcnt[wz], wmin[wz])
    return road, wide


def find_structures(s, clear_raw, opts: dict | None = None, v=None, wide=None):
    """Find and classify overhead structures.

    Parameters
    ----------
    s : (N,) float64
        Contract chainage of the overhead points that lie above the road (m).
    clear_raw : (N,) float64
        Their raw height above the road (m), used for the kind only.
    v : (N,) float64, optional
        Their lateral offset (m): a structure whose underside is vaulted
        across the road (``arch_m`` higher in the middle than at the sides)
        is a tunnel even when the survey saw only a short piece of it.
    wide : (s, v, h) arrays, optional
        All overhead points, also outside the lanes, for the vault test (a
        tunnel's vault comes down beyond the edge lines).
    opts : dict, optional
        Overrides of :data:`DEFAULTS`.

    Returns
    -------
    list of dict
        ``start_chainage_m``, ``end_chainage_m``, ``kind``, ``n_points``,
        ``lowest_raw_m`` per structure, in chainage order.
    """
    o = dict(DEFAULTS)
    o.update(opts or {})
    occ = Occupancy(o["bin_m"])
    occ.add(s, clear_raw, v, wide=wide)
    return find_structures_binned(occ, o)


def find_structures_binned(occ: Occupancy, opts: dict | None = None):
    """:func:`find_structures` from an :class:`Occupancy` (same result,
    except that the vault test takes the lateral cells of the structure's
    chainage bins rather than of its exact extent)."""
    o = dict(DEFAULTS)
    o.update(opts or {})
    bins, cnt, smin, smax, hmin = occ.road_bins()
    if bins.size == 0:
        return []
    occupied = cnt >= o["min_pts_bin"]
    on = np.flatnonzero(occupied)
    if on.size == 0:
        return []
    b = occ.bin_m
    # runs of occupied bins, gaps up to merge_gap merged
    gap = np.diff(bins[on]) * b - b
    cut = np.flatnonzero(gap > o["merge_gap_m"])
    starts = np.r_[bins[on[0]], bins[on[cut + 1]]]
    ends = np.r_[bins[on[cut]], bins[on[-1]]]
    wb, wc, wcnt, wh = occ.wide_cells()
    out = []
    for a, e in zip(starts, ends, strict=False):      # one iteration per structure
        # a bin right at either end holding a pair of points is the
        # structure's edge (a sign panel's bottom cut by two beams of one
        # scan), not a stray echo
        edge = ((bins == a - 1) | (bins == e + 1)) & (cnt >= o["min_pts_edge"])
        m = ((bins >= a) & (bins <= e)) | edge
        n_pts = int(cnt[m].sum())
        if n_pts < o["min_pts"]:
            continue
        # extent: robust ends (a stray echo in the first/last bin is cut by
        # the occupancy; the extreme points of occupied bins remain)
        st, en = float(smin[m].min()), float(smax[m].max())
        length = en - st
        low = float(hmin[m].min())
        arched = False
        if length >= o["bridge_min_m"] and wb.size:
            mw = (wb >= a) & (wb <= e)
            arched = _vaulted_cells(wc[mw], wcnt[mw], wh[mw], o["arch_m"])
        if length >= o["tunnel_min_m"] or arched:
            kind = "tunnel"
        elif length >= o["bridge_min_m"]:
            kind = "bridge"
        elif low < o["barrier_max_m"]:
            kind = "barrier"
        else:
            kind = "overhead"
        out.append(dict(start_chainage_m=st, end_chainage_m=en, kind=kind, vaulted=bool(arched),
                        n_points=n_pts, lowest_raw_m=low))
    return out


def _vaulted_cells(c, cnt, h, arch_m, wall_below_m: float = 3.0):
    """True when the underside is a vault across the road, from (0.5 m lateral
    bin, count, lowest h) cells.

    Bins whose lowest point is a wall or a pier (lower than ``wall_below_m``)
    are dropped; a vault rises from both ends of what is left to a crown
    ``arch_m`` higher, inside.  A flat or tilted deck (crossfall) has its
    highest bin at one end.
    """
    if cnt.sum() < 50:
        return False
    c0 = int(c.min())
    n = int(c.max()) - c0 + 1
    low = np.full(n, np.inf)
    np.minimum.at(low, c - c0, h)
    tot = np.bincount(c - c0, weights=cnt, minlength=n)
    good = np.flatnonzero((tot >= 5) & np.isfinite(low) & (low > wall_below_m))
    if good.size < 8:
        return False
    prof = low[good]
    sides = max(np.median(prof[:2]), np.median(prof[-2:]))
    j = int(np.argmax(prof))
    return bool(2 <= j < prof.size - 2 and prof[j] - sides >= arch_m)
