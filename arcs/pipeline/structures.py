"""Overhead structures along the drive.

A structure is a stretch of chainage with overhead points above the road
(inside the road borders, between ``h_min_m`` and the clearance search
height ``h_max_m`` above the road surface).  Occupied chainage bins are
joined into runs; runs closer than ``merge_gap_m`` are one structure (the
joints of a bridge deck, light openings in a tunnel roof).  A bin right at
either end of a run holding a pair of points is the structure's edge (the
bottom of a sign panel cut by two beams of one scan), a lone echo is not.

A structure spans the carriageway: its points above the lanes reach at
least ``span_min_m`` across (0.5 m lateral cells holding points, a gap of
one cell bridged).  Street furniture beside the road (a lamp column and its
arm, a signal head, a shelter's roof, a tree) reaching a little over the
road's edge is not a structure: it is dropped and no lane is measured
under it, also where it stands near a structure (a part at either end of a
run, ``part_gap_m`` from the rest, not reaching across).

The kind follows from what is over the road and what is beside it (the
profile scanner's points beyond the road's borders, up to ``side_reach_m``
out, binned by chainage and height: :meth:`Occupancy.add_beside`).  Along
the structure, in blocks of ``wall_block_m`` where its underside was seen
and a profile scan swept the road, a side is *walled* when its points fill
(``wall_fill``) the height bands from ``wall_lo_m`` up to half a metre
below the lowest underside there: a wall from the ground to the ceiling.  A guard rail or a noise barrier
does not reach the ceiling; a pier does, but only for a block or two.

- ``tunnel``  a continuous ceiling with walls on both sides for most of its
  length (``wall_frac`` of the blocks on each side), and long
  (>= ``tunnel_min_m``) or vaulted across the road (``arch_m``: a short
  piece of a tunnel seen at the start or end of a survey),
- ``bridge``  any other deck (>= ``bridge_min_m``), however long: open
  sides or piers,
- ``barrier`` short and low (an over-height protection barrier, APB, hangs
  at the posted clearance of the tunnel behind it: lower than ``barrier_max_m``),
- ``overhead`` short and high (sign gantry, cables, pipes).

Without points beside the road (:func:`find_structures` given only the
overhead points) the sides are unknown and a long or vaulted structure is a
tunnel; a side the profile scanner never sees (``Occupancy.unseen``) is not
held against a tunnel.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["find_structures", "find_structures_binned", "kind_doubt", "Occupancy", "DEFAULTS"]

DEFAULTS = dict(
    bin_m=0.25,          # chainage bin of the occupancy
    min_pts_bin=3,       # points in a bin to call it occupied (not a stray echo)
    min_pts_edge=2,      # ... or this many in the bin right at either end of occupied ones
    merge_gap_m=3.0,     # shorter gaps are joints inside one structure
    min_pts=15,          # a structure needs at least this many points
    tunnel_min_m=40.0,
    bridge_min_m=4.0,
    barrier_max_m=4.9,
    beam_margin_m=0.3,   # a short structure's beam this far above barrier_max_m: a gantry's
    panel_min_m=1.5,     # below a short structure's beam, a run of cells this wide hanging: a sign panel
    column_below_m=3.0,  # a short structure's lateral cell lower than this: a column, not what hangs
    arch_m=0.35,         # underside rising this much from the sides to the middle: a vault
    span_min_m=2.0,      # a structure reaches this far across the lanes (less: street furniture)
    part_gap_m=1.5,      # a part of a run this far from the rest may be street furniture beside it
    wall_block_m=1.0,    # along the structure, blocks in which each side is walled or not
    wall_lo_m=1.0,       # a wall fills the height bands from here (above a guard rail) ...
    wall_below_ceiling_m=0.5,   # ... up to this far below the lowest underside of the block
    wall_fill=0.8,       # fraction of those bands holding points
    wall_min_pts=2,      # points in a band (per block and side) to fill it
    wall_frac=0.6,       # a tunnel: blocks walled on each side, and blocks with a ceiling
    doubt_walled_frac=0.3,     # kind_doubt: a long bridge walled on both sides over this much
    doubt_walled_margin=0.1,   # ... a tunnel walled over less than wall_frac + this
    doubt_beam_m=0.35,   # ... an overhead whose beam hangs less than this above barrier_max_m
    doubt_top_m=0.3,     # ... a barrier with a beam this far above barrier_max_m over part of the width
)


class Occupancy:
    """Where overhead points lie along the drive, binned: what
    :func:`find_structures` needs, accumulated chunk by chunk so that the
    points themselves need not be held.

    Per chainage bin (``bin_m``) of the points above the road: count,
    lowest and highest chainage, lowest raw height; per (chainage bin,
    0.5 m lateral bin) of the points for the vault test: count and lowest
    raw height, and of the points above the road (the span across it):
    count; per (chainage bin of ``side_bin_m``, side, height band
    ``h_bin_m``) of the points beside the road (:meth:`add_beside`): count.
    ``unseen`` names the sides ("left", "right") the profile scanner never
    sees.
    """

    def __init__(self, bin_m: float = DEFAULTS["bin_m"], v_bin_m: float = 0.5,
                 h_bin_m: float = 0.5, side_reach_m: float = 5.0, side_bin_m: float = 1.0):
        self.bin_m = float(bin_m)
        self.side_bin_m = float(side_bin_m)
        self.side_inset_m = 0.3
        self.v_bin_m = float(v_bin_m)
        self.h_bin_m = float(h_bin_m)
        self.side_reach_m = float(side_reach_m)
        self._n_bands = int(np.ceil(10.0 / self.h_bin_m))   # bands up to 10 m (the last: all above)
        self._road = []      # (bin, count, smin, smax, hmin) per add
        self._wide = []      # (bin, vbin, count, hmin) per add
        self._roadv = []     # (bin, vbin, count) of the points above the road, per add
        self._side = []      # (side bin, side, hband, count) per add_beside
        self.beside = False  # add_beside was called: the sides are known
        self.unseen: tuple[str, ...] = ()

    def add_beside(self, s, v, h, coef, left, right, mask=None) -> None:
        """Add the points of profile scans beside the road: chainage ``s``,
        lateral ``v`` and height ``h`` above the path, with their scan's road
        section (``coef`` (N, 3): road height c0 + c1 v + c2 v^2; road borders
        ``left``, ``right`` (N,)); only those of ``mask`` if given.  Points
        beyond a border by at most ``side_reach_m`` (or inside it by
        ``side_inset_m``: a wall standing at the border has its points on
        either side of the road's outermost point) count, with their height
        above the road at that border; points on the road surface (within
        0.3 m of it) count as side 0 (where a profile scan swept); the others
        (far out, above the road, no section) are ignored.  One compiled
        pass, no copies."""
        self.beside = True
        s = np.ascontiguousarray(s, float)
        if s.size == 0:
            return
        mask = np.ones(s.size, np.bool_) if mask is None else np.ascontiguousarray(mask, np.bool_)
        out = _beside_kernel(s, np.ascontiguousarray(v, float), np.ascontiguousarray(h, float),
                             np.ascontiguousarray(np.asarray(coef, float).reshape(-1, 3)),
                             np.ascontiguousarray(left, float), np.ascontiguousarray(right, float), mask,
                             self.side_bin_m, self.h_bin_m, self._n_bands, self.side_reach_m,
                             self.side_inset_m)
        if out[0].size:
            self._side.append(out)
        if len(self._side) >= 32:
            self.side_cells()        # merged now and then: a long drive's cells stay few

    def side_cells(self):
        """(side bin (``side_bin_m``), side (+1 left, -1 right, 0 the road
        surface), height band, count) merged over every add_beside."""
        if not self._side:
            z = np.zeros(0, np.int64)
            return z, z, z, z
        b, sd, j, cnt = (np.concatenate(x) for x in zip(*self._side, strict=True))
        key = np.stack([b, sd, j], axis=1)
        u, inv = np.unique(key, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        out_c = np.bincount(inv, weights=cnt, minlength=len(u)).astype(np.int32)
        self._side = [(u[:, 0], u[:, 1].astype(np.int8), u[:, 2].astype(np.int8), out_c)]
        return self._side[0]

    def add(self, s, h, v=None, *, wide=None):
        """Add points above the road ``(s, h)`` (lateral ``v``: their span
        across the road), and the points for the vault test ``wide = (s, v,
        h)`` (default: the same)."""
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
            if v is not None:
                c = np.floor(np.asarray(v, float) / self.v_bin_m).astype(np.int64)
                c0 = int(c.min())
                nc = int(c.max()) - c0 + 1
                rc = np.bincount(i * nc + (c - c0))
                rz = np.flatnonzero(rc)
                self._roadv.append((rz // nc + b0, rz % nc + c0, rc[rz]))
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
        road, wide, roadv = _occupancy_kernel(s, ds, np.ascontiguousarray(h), np.ascontiguousarray(v),
                                              np.ascontiguousarray(inroad, bool), self.bin_m, self.v_bin_m)
        if road[0].size:
            self._road.append(road)
            self._roadv.append(roadv)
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

    def road_cells(self):
        """(bin, vbin, count) of the points above the road, merged over every add."""
        if not self._roadv:
            z = np.zeros(0, np.int64)
            return z, z, z
        b, c, cnt = (np.concatenate(x) for x in zip(*self._roadv, strict=True))
        key = np.stack([b, c], axis=1)
        u, inv = np.unique(key, axis=0, return_inverse=True)
        out_c = np.bincount(inv.reshape(-1), weights=cnt, minlength=len(u)).astype(np.int64)
        self._roadv = [(u[:, 0], u[:, 1], out_c)]
        return u[:, 0], u[:, 1], out_c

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
    smax, hmin) of the in-road points, (bin, vbin, count, hmin) of all,
    (bin, vbin, count) of the in-road points); chainage s_base + ds (ds may
    be empty: s_base)."""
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
    rcnt = np.zeros(nb * nc, np.int64)
    for i in range(n):
        b = int(np.floor(s[i] / bin_m) - b_lo)
        c = int(np.floor(v[i] / v_bin_m) - c_lo)
        k = b * nc + c
        wcnt[k] += 1
        wmin[k] = min(wmin[k], h[i])
        if inroad[i]:
            cnt[b] += 1
            rcnt[k] += 1
            smin[b] = min(smin[b], s[i])
            smax[b] = max(smax[b], s[i])
            hmin[b] = min(hmin[b], h[i])
    nz = np.flatnonzero(cnt)
    wz = np.flatnonzero(wcnt)
    b0 = np.int64(b_lo)
    c0 = np.int64(c_lo)
    road = (nz + b0, cnt[nz], smin[nz], smax[nz], hmin[nz])
    wide = (wz // nc + b0, wz % nc + c0, wcnt[wz], wmin[wz])
    rz = np.flatnonzero(rcnt)
    roadv = (rz // nc + b0, rz % nc + c0, rcnt[rz])
    return road, wide, roadv


@njit(cache=True)
def _beside_kernel(s, v, h, coef, left, right, mask, side_bin_m, h_bin_m, n_bands, reach, inset_m):
    """Occupancy.add_beside's cells in one pass: (side bin, side, band, count)."""
    n = s.size
    side = np.zeros(n, np.int8)
    keep = np.zeros(n, np.bool_)
    band = np.zeros(n, np.int64)
    b_lo = np.inf
    b_hi = -np.inf
    for i in range(n):
        if not mask[i]:
            continue
        lf = left[i]
        rt = right[i]
        if not (lf == lf and rt == rt and h[i] == h[i]):
            continue
        inset = min(inset_m, 0.25 * (lf - rt))
        d_l = v[i] - lf
        d_r = rt - v[i]
        if d_l > -inset:
            k, d, vb = 1, d_l, lf
        elif d_r > -inset:
            k, d, vb = -1, d_r, rt
        else:
            k, d, vb = 0, 0.0, v[i]
        hh = h[i] - (coef[i, 0] + coef[i, 1] * vb + coef[i, 2] * vb * vb)
        if k == 0:
            if abs(hh) > 0.3:
                continue
        elif d > reach or hh < 0:
            continue
        j = int(np.floor(max(hh, 0.0) / h_bin_m))
        side[i] = k
        band[i] = min(j, n_bands - 1)
        keep[i] = True
        b = np.floor(s[i] / side_bin_m)
        b_lo = min(b_lo, b)
        b_hi = max(b_hi, b)
    if not b_lo <= b_hi:
        z = np.zeros(0, np.int64)
        return z, np.zeros(0, np.int8), np.zeros(0, np.int8), np.zeros(0, np.int32)
    nb = int(b_hi - b_lo) + 1
    cnt = np.zeros(nb * 3 * n_bands, np.int32)
    for i in range(n):
        if keep[i]:
            b = int(np.floor(s[i] / side_bin_m) - b_lo)
            cnt[(b * 3 + side[i] + 1) * n_bands + band[i]] += 1
    nz = np.flatnonzero(cnt)
    bs = nz // n_bands
    return (bs // 3 + np.int64(b_lo), (bs % 3 - 1).astype(np.int8), (nz % n_bands).astype(np.int8),
            cnt[nz])


def find_structures(s, clear_raw, opts: dict | None = None, v=None, wide=None, beside=None):
    """Find and classify overhead structures.

    Parameters
    ----------
    s : (N,) float64
        Contract chainage of the overhead points that lie above the road (m).
    clear_raw : (N,) float64
        Their raw height above the road (m), used for the kind only.
    v : (N,) float64, optional
        Their lateral offset (m): how far across the road a structure
        reaches (less than ``span_min_m``: not one).
    wide : (s, v, h) arrays, optional
        All overhead points, also outside the lanes (default: those above
        the road), for the vault test: a structure whose underside is
        vaulted across the road (``arch_m`` higher in the middle than at the
        sides; a tunnel's vault comes down beyond the edge lines) may be a
        tunnel even when the survey saw only a short piece of it.
    beside : (s, v, h, coef, left, right) arrays, optional
        Profile-scan points with their road sections, for the walls
        (:meth:`Occupancy.add_beside`).
    opts : dict, optional
        Overrides of :data:`DEFAULTS`.

    Returns
    -------
    list of dict
        ``start_chainage_m``, ``end_chainage_m``, ``kind``, ``n_points``,
        ``lowest_raw_m``, ``vaulted``, ``walled`` (None: not judged),
        ``wall_frac``, ``span_m`` per structure, in chainage order.
    """
    o = dict(DEFAULTS)
    o.update(opts or {})
    occ = Occupancy(o["bin_m"])
    occ.add(s, clear_raw, v, wide=wide)
    if beside is not None:
        occ.add_beside(*beside)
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
    rvb, rvc, rvcnt = occ.road_cells()
    side = occ.side_cells() if occ.beside else None
    seen = [k for k, name in ((1, "left"), (-1, "right")) if name not in occ.unseen]
    out = []
    occ_bins = bins[on]
    for a, e in zip(starts, ends, strict=False):      # one iteration per structure
        if rvb.size:
            # street furniture at either end (a lamp arm a few metres before
            # a bridge) is not part of the structure: no lane is measured under it
            a, e = _trim_furniture(occ_bins, a, e, (rvb, rvc, rvcnt), occ.v_bin_m, b, o)
        # a bin right at either end holding a pair of points is the
        # structure's edge (a sign panel's bottom cut by two beams of one
        # scan), not a stray echo
        edge = ((bins == a - 1) | (bins == e + 1)) & (cnt >= o["min_pts_edge"])
        m = ((bins >= a) & (bins <= e)) | edge
        n_pts = int(cnt[m].sum())
        if n_pts < o["min_pts"]:
            continue
        mv = (rvb >= a - 1) & (rvb <= e + 1)
        span = _span_cells(rvc[mv], rvcnt[mv], occ.v_bin_m) if rvb.size else np.inf
        if span < o["span_min_m"]:
            continue            # beside the road, reaching a little over it: street furniture
        # extent: robust ends (a stray echo in the first/last bin is cut by
        # the occupancy; the extreme points of occupied bins remain)
        st, en = float(smin[m].min()), float(smax[m].max())
        length = en - st
        low = float(hmin[m].min())
        arched = False
        if length >= o["bridge_min_m"] and wb.size:
            mw = (wb >= a) & (wb <= e)
            arched = _vaulted_cells(wc[mw], wcnt[mw], wh[mw], o["arch_m"])
        walled, fr = None, {}
        if side is not None and seen and length >= o["bridge_min_m"]:
            mr = (bins >= a) & (bins <= e)
            fr = _wall_fractions(bins[mr], cnt[mr], hmin[mr], side, seen, a, b, occ, o)
            walled = bool(min(fr.values()) >= o["wall_frac"])
        if (length >= o["tunnel_min_m"] or arched) and walled is not False:
            kind = "tunnel"
        elif length >= o["bridge_min_m"]:
            kind = "bridge"
        else:
            kind = None
        ev = dict(length_m=round(length, 2), span_m=round(float(span), 2))
        if fr:
            ev.update({f"walled_{k}": round(v, 2) for k, v in fr.items()})
        if kind is None:
            mw = (wb >= a - 1) & (wb <= e + 1)
            if rvb.size and mv.any():
                mw &= (wc >= int(rvc[mv].min())) & (wc <= int(rvc[mv].max()))
            beam, hang, top, panel = _hanging(wc[mw], wcnt[mw], wh[mw], o["column_below_m"], occ.v_bin_m)
            if beam is None:
                beam = top = low
            ev.update(beam_m=round(beam, 2), top_m=round(top, 2), lowest_m=round(low, 2),
                      hanging_m=round(hang, 2), panel_m=round(panel, 2))
            # a beam well above the line is a gantry's (sign panels hang
            # under it): the beam tells the kind; a barrier's poles or
            # chains hang from a lower beam: their bottoms do
            height = beam if beam >= o["barrier_max_m"] + o["beam_margin_m"] else beam - hang
            ev["height_m"] = round(height, 2)
            kind = "barrier" if height < o["barrier_max_m"] else "overhead"
        out.append(dict(start_chainage_m=st, end_chainage_m=en, kind=kind, vaulted=bool(arched),
                        walled=walled, wall_frac=fr, span_m=float(span), n_points=n_pts,
                        lowest_raw_m=low, kind_evidence=ev, kind_doubt=kind_doubt(kind, ev, o)))
    return out


_NAMES = {"tunnel": "a tunnel", "bridge": "a bridge", "barrier": "a barrier", "overhead": "an overhead structure"}


def kind_doubt(kind: str, ev: dict, opts: dict | None = None) -> str | None:
    """Why the evidence ``ev`` (a structure's ``kind_evidence``) admits
    another kind than ``kind``: one sentence, or None when it does not.

    - a long deck reported a bridge with walls on both sides over part of
      its length (``doubt_walled_frac`` .. ``wall_frac``): a tunnel whose
      walls the scanner saw only in part;
    - a tunnel whose walls are only just enough (below ``wall_frac`` +
      ``doubt_walled_margin``);
    - a short structure reported overhead whose beam hangs within
      ``doubt_beam_m`` above ``barrier_max_m``: a height-limit portal or APB
      is as likely;
    - one reported a barrier with a beam above ``barrier_max_m`` over part
      of the width (``top_m``, lower things under the rest): a gantry's sign
      panels under its beam."""
    o = dict(DEFAULTS)
    o.update(opts or {})
    lim = o["barrier_max_m"]
    walls = [ev[k] for k in ("walled_left", "walled_right") if k in ev]
    if kind in ("tunnel", "bridge") and walls:
        w = min(walls)
        wtxt = f"walls from the ground to the ceiling on both sides over {100 * w:.0f} % of its length"
        if kind == "bridge" and ev.get("length_m", 0.0) >= o["tunnel_min_m"] \
                and o["doubt_walled_frac"] <= w < o["wall_frac"]:
            return (f"{wtxt}: a tunnel needs {100 * o['wall_frac']:.0f} % (walls beyond the scanner's "
                    f"reach or hidden by traffic are not seen); reported as a bridge")
        if kind == "tunnel" and w < o["wall_frac"] + o["doubt_walled_margin"]:
            return f"{wtxt}, just over the {100 * o['wall_frac']:.0f} % a tunnel needs: it may be a bridge"
        return None
    beam, top, height = ev.get("beam_m"), ev.get("top_m"), ev.get("height_m", ev.get("beam_m"))
    if kind == "overhead" and height is not None and height < lim + o["doubt_beam_m"]:
        return (f"its underside is at {height:.2f} m over most of the lanes, within {o['doubt_beam_m']:.2f} m "
                f"of the {lim:.2f} m that parts {_NAMES['barrier']} from {_NAMES['overhead']}: "
                f"a height-limit portal is as likely; reported as {_NAMES['overhead']}")
    if kind == "barrier" and top is not None and top >= lim + o["doubt_top_m"]:
        return (f"its underside is at {beam:.2f} m over most of the lanes but {top:.2f} m over part of them: "
                f"sign panels under a gantry's beam, or a barrier; reported as {_NAMES['barrier']}")
    panel, low = ev.get("panel_m"), (beam - ev["hanging_m"]) if "hanging_m" in ev and beam is not None else None
    if kind == "overhead" and panel is not None and low < lim and panel < o["panel_min_m"]:
        return (f"narrow things (poles, chains: at most {panel:.1f} m wide) hang to {low:.2f} m under a beam at "
                f"{beam:.2f} m: a barrier's, or a gantry's; reported as {_NAMES['overhead']}")
    return None


def _trim_furniture(occ_bins, a, e, cells, v_bin_m, bin_m, o):
    """The run of occupied chainage bins ``a`` .. ``e`` without the parts at
    either end (separated from the rest by more than ``part_gap_m``) that do
    not reach ``span_min_m`` across the lanes: street furniture beside a
    structure."""
    rb, rc, rn = cells
    ob = occ_bins[(occ_bins >= a) & (occ_bins <= e)]
    cut = np.flatnonzero(np.diff(ob) * bin_m - bin_m > o["part_gap_m"])
    if cut.size == 0:
        return a, e
    lo = list(np.r_[ob[0], ob[cut + 1]])
    hi = list(np.r_[ob[cut], ob[-1]])

    def spans(i):
        m = (rb >= lo[i] - 1) & (rb <= hi[i] + 1)
        return _span_cells(rc[m], rn[m], v_bin_m) >= o["span_min_m"]

    while len(lo) > 1 and not spans(0):
        lo.pop(0)
        hi.pop(0)
    while len(lo) > 1 and not spans(len(lo) - 1):
        lo.pop()
        hi.pop()
    return lo[0], hi[-1]


def _span_cells(c, cnt, v_bin_m, min_pts: int = 2):
    """How far across the road a structure's overhead points reach (m): the
    longest run of lateral cells holding ``min_pts`` points, a gap of one
    cell bridged (a beam between two sign panels, a dark stripe)."""
    if c.size == 0:
        return 0.0
    c0 = int(c.min())
    tot = np.bincount(c - c0, weights=cnt)
    idx = np.flatnonzero(tot >= min_pts)
    if idx.size == 0:
        return 0.0
    cut = np.flatnonzero(np.diff(idx) > 2)
    lo = np.r_[idx[0], idx[cut + 1]]
    hi = np.r_[idx[cut], idx[-1]]
    return float((hi - lo + 1).max() * v_bin_m)


def _wall_fractions(rb, rcnt, rh, side, seen, a, bin_m, occ, o):
    """Over the structure's chainage bins ``a``.., the fraction of the blocks
    where the ceiling was seen in which each seen side has a wall from the
    ground to the ceiling, {"left": f, "right": f, "ceiling": f}; "ceiling"
    the fraction of all blocks where the ceiling was seen (continuous).
    Only blocks with profile-scan points on the road surface count (an
    open side may hold no point at all: the ground beyond the reach).

    ``rb, rcnt, rh``: the structure's road bins (bin, count, lowest height);
    ``side``: :meth:`Occupancy.side_cells`."""
    blk = o["wall_block_m"]
    s0 = a * bin_m
    kb = np.floor((rb - a) * bin_m / blk).astype(np.int64)
    nblk = int(kb.max()) + 1
    ceil = np.full(nblk, np.inf)
    ok = rcnt >= o["min_pts_bin"]
    np.minimum.at(ceil, kb[ok], rh[ok])
    has = np.isfinite(ceil)
    fr = {"ceiling": float(has.mean())}
    sb, sd, sj, sc = side
    h_bin_m = occ.h_bin_m
    kb_side = np.floor(((sb + 0.5) * occ.side_bin_m - s0) / blk).astype(np.int64)   # by the bin's middle
    m = (kb_side >= 0) & (kb_side < nblk)
    kb_side, sd, sj, sc = kb_side[m], sd[m], sj[m].astype(np.int64), sc[m]
    # blocks a profile scan swept (its road points): a block between two
    # scans at speed, or of a lost scan, says nothing about the walls
    road = sd == 0
    if road.any():
        has &= np.bincount(kb_side[road], minlength=nblk) > 0
    if not has.any():
        return fr | {"left": 0.0, "right": 0.0}
    j_lo = int(np.ceil(o["wall_lo_m"] / h_bin_m - 1e-9))
    top = np.where(has, ceil - o["wall_below_ceiling_m"], 0.0)
    j_hi = np.maximum(np.floor(top / h_bin_m + 1e-9).astype(np.int64), j_lo + 3)   # bands j_lo .. j_hi - 1
    blocks = np.flatnonzero(has)
    need = j_hi - j_lo
    for k in seen:
        ms = (sd == k) & (sj >= j_lo)
        kb_s = kb_side[ms]
        js = sj[ms]
        inside = js < j_hi[kb_s]
        kb_s, js, n = kb_s[inside], js[inside] - j_lo, sc[ms][inside]
        nj = int(need.max())
        pts = np.bincount(kb_s * nj + js, weights=n, minlength=nblk * nj).reshape(nblk, nj)
        filled = (pts >= o["wall_min_pts"]).sum(axis=1)          # bands holding points, per block
        wall = filled[blocks] >= o["wall_fill"] * need[blocks]
        fr["left" if k > 0 else "right"] = float(wall.mean())
    return fr


def _hanging(c, cnt, h, column_below_m, v_bin_m: float = 0.5, lowered_m: float = 0.1, min_pts: int = 2):
    """A short structure's beam and what hangs from it, from its (0.5 m
    lateral cell, count, lowest h) cells across the lanes: (the beam's
    underside, how far the lowest thing hangs below it) in m.  The beam is
    the upper quartile of the cells' lowest points (a sign panel or the
    poles of an APB hang below it over part of the width); cells lower than
    ``column_below_m`` are columns standing in the lanes, not the structure
    over them; also the 90th percentile (the beam where a gantry's panels
    hang under most of it) and the width of the widest run of neighbouring
    cells more than ``lowered_m`` below the beam (a sign panel; the poles
    of an APB are narrow and apart).  (None, 0.0, None, 0.0) without such
    cells."""
    if c.size == 0:
        return None, 0.0, None, 0.0
    c0 = int(c.min())
    n = int(c.max()) - c0 + 1
    low = np.full(n, np.inf)
    np.minimum.at(low, c - c0, h)
    tot = np.bincount(c - c0, weights=cnt, minlength=n)
    good = (tot >= min_pts) & np.isfinite(low) & (low >= column_below_m)
    if not good.any():
        return None, 0.0, None, 0.0
    idx = np.flatnonzero(good)
    prof = low[idx]
    beam = float(np.percentile(prof, 75))
    # the widest run of neighbouring cells hanging below the beam: a panel
    lw = idx[prof < beam - lowered_m]
    panel = 0.0
    if lw.size:
        cut = np.flatnonzero(np.diff(lw) > 1)
        panel = float((np.r_[lw[cut], lw[-1]] - np.r_[lw[0], lw[cut + 1]] + 1).max() * v_bin_m)
    return beam, float(beam - prof.min()), float(np.percentile(prof, 90)), panel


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
