"""The per-lane search: the minimum clearance of one lane under one
structure.

Candidates are the lowest overhead points of each sensor above the lane
(by their quick height above the scan's road profile, and the lowest per
band and strip across it); each gets an underside fit
(:mod:`arcs.pipeline.underside`) and the road under it on the same plumb
line (:mod:`arcs.pipeline.lane_road`). The lane clearance is the smallest
fitted clearance; the detail scanner is used wherever it sees the
underside, the profile scanner elsewhere (and where the detail scanner's
beams there all lie more than ``detail_miss_m`` above the profile
scanner's underside: the edge of its fan crossed an object's side above
the bottom the profile scan hit); the winner is refitted over a wider
neighbourhood (the lowest of many fits is itself biased low by its own
noise), its uncertainty (1 sigma, :meth:`LaneSearch._unc`) with half the
refit's change.

Entry point: :meth:`LaneSearch._lane`; :class:`_Groups` holds a structure's
points by sensor and lane.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from arcs.pipeline import road as _road
from arcs.pipeline.clearance_options import _opt
from arcs.pipeline.cross_check import cross_check
from arcs.pipeline.lane_trust import lane_trust
from arcs.pipeline.thin_parts import lane_scans, lowest_scans
from arcs.pipeline.underside import _near


@njit(cache=True)
def _group_starts(ins, lane, sensor, ns, n_keys, by_lane):
    """Group offsets of the points ``ins`` by key = lane * ns + sensor
    (``by_lane``) or sensor: (n_keys + 1,) starts."""
    starts = np.zeros(n_keys + 1, np.int64)
    for i in range(ins.size):
        if ins[i]:
            g = np.int64(lane[i]) * ns + sensor[i] if by_lane else np.int64(sensor[i])
            starts[g + 1] += 1
    for g in range(n_keys):
        starts[g + 1] += starts[g]
    return starts


@njit(cache=True)
def _group_fill(ins, lane, sensor, ns, by_lane, starts, order):
    """A stable counting sort into ``order`` (see _index_by)."""
    fill = starts[:-1].copy()
    for i in range(ins.size):
        if ins[i]:
            g = np.int64(lane[i]) * ns + sensor[i] if by_lane else np.int64(sensor[i])
            order[fill[g]] = i
            fill[g] += 1


def _index_by(ins, lane, sensor, ns, n_keys, by_lane, dtype=np.int64):
    """The points ``ins`` grouped by key = lane * ns + sensor (``by_lane``)
    or sensor (a stable counting sort): group g is
    ``order[starts[g]:starts[g + 1]]``, ascending (what
    np.flatnonzero(ins & (key == g)) gives, for every g in one pass)."""
    starts = _group_starts(ins, lane, sensor, ns, n_keys, by_lane)
    order = np.empty(int(starts[-1]), dtype)
    _group_fill(ins, lane, sensor, ns, by_lane, starts, order)
    return starts, order


class _Groups:
    """A structure's points by sensor (int32) and by lane and sensor
    (indices into its point arrays, ascending)."""

    def __init__(self, ins, lane, sensor, n_sensors):
        ns = max(int(n_sensors), int(sensor.max(initial=-1)) + 1, 1)
        self.ns = ns
        self.nl = int(lane.max(initial=0)) + 1
        self._s = _index_by(ins, lane, sensor, ns, ns, False, np.int32)   # (a tunnel's millions)
        self._ls = _index_by(ins, lane, sensor, ns, self.nl * ns, True)

    def sensor(self, k):
        starts, order = self._s
        return order[starts[k]:starts[k + 1]] if k < self.ns else order[:0]

    def lane_sensor(self, ln, k):
        starts, order = self._ls
        g = ln * self.ns + k
        return order[starts[g]:starts[g + 1]] if 0 <= ln < self.nl and k < self.ns else order[:0]

    def top_lane(self):
        """The highest lane number (> 0) holding points, 0 if none."""
        return max((ln for ln in range(1, self.nl) if self.lane_count(ln)), default=0)

    def lane_count(self, ln):
        starts, _order = self._ls
        if not 0 <= ln < self.nl:
            return 0
        return int(starts[(ln + 1) * self.ns] - starts[ln * self.ns])


def _s_of(ov, idx):
    """Contract chainage of the structure points ``idx`` (sh + ds)."""
    return ov["sh"][idx] + ov["ds"][idx]


def _candidates(ck, hq, v, n_all: int, n_bin: int, bin_m: float, also=()):
    """The points ``ck`` that get a local fit (ascending): the ``n_all``
    lowest by the quick clearance ``hq``, and the ``n_bin`` lowest of every
    ``bin_m`` band across the road (lateral ``v``), and likewise for every
    further ``(n_bin, bin_m)`` of ``also``."""
    if ck.size <= n_all:
        return ck
    q = np.asarray(hq[ck], float)
    pick = np.zeros(ck.size, np.bool_)
    pick[np.argpartition(q, n_all - 1)[:n_all]] = True
    for nb, width in ((n_bin, bin_m), *also):
        if nb <= 0:
            continue
        vb = np.asarray(v[ck], float) / width
        b = np.floor(vb).astype(np.int64)
        if not np.isfinite(vb).all():            # (never for stored points) the sorting way
            o = np.lexsort((q, b))               # by band, then lowest first
            bs = b[o]
            first = np.r_[0, np.flatnonzero(bs[1:] != bs[:-1]) + 1]
            rank = np.arange(o.size) - np.repeat(first, np.diff(np.r_[first, o.size]))
            pick[o[rank < nb]] = True
            continue
        # the nb lowest of every band in one pass (a tunnel lane holds
        # millions of points: sorting them all by band and height took most
        # of the per-lane search); the same points as that sort, ties to the
        # earlier
        _lowest_per_band(q, b - b.min(), int(b.max() - b.min()) + 1, int(nb), pick)
    return np.unique(ck[np.flatnonzero(pick)])


@njit(cache=True)
def _lowest_per_band(q, band, n_bands, k, pick):
    """Mark in ``pick`` the ``k`` lowest ``q`` of every band (0 ..
    n_bands - 1): what a stable sort by (band, q) then its first ``k`` per
    band gives (NaN after every number, ties to the lower index)."""
    kq = np.empty((n_bands, k))
    ki = np.empty((n_bands, k), np.int64)
    cnt = np.zeros(n_bands, np.int64)
    for i in range(q.size):
        g = band[i]
        x = q[i]
        c = cnt[g]
        if c == k:
            w = kq[g, k - 1]
            # not lower than the band's k-th lowest: out (an equal one came first)
            if x != x or (w == w and not x < w):
                continue
            c = k - 1
        else:
            cnt[g] = c + 1
        # insert after every kept one not above it (they came first)
        j = c
        while j > 0:
            y = kq[g, j - 1]
            if x == x and (y != y or x < y):
                kq[g, j] = y
                ki[g, j] = ki[g, j - 1]
                j -= 1
            else:
                break
        kq[g, j] = x
        ki[g, j] = i
    for g in range(n_bands):
        for j in range(cnt[g]):
            pick[ki[g, j]] = True


@njit(cache=True)
def _in_range(sh, ds, s0, s1):
    """s0 <= sh + ds <= s1 (the points' contract chainage, not materialised)."""
    out = np.empty(sh.size, np.bool_)
    for i in range(sh.size):
        s = sh[i] + np.float64(ds[i])
        out[i] = s >= s0 and s <= s1
    return out


@njit(cache=True)
def _bin_min(sh, ds, h, ins, lane, ln, s0, width):
    """Lowest ``h`` per ``width`` bin of contract chainage (sh + ds) from
    ``s0`` of the points ``ins`` in lane ``ln`` (NaN for an empty bin), up
    to the last occupied."""
    nb = 0
    for i in range(sh.size):
        if ins[i] and lane[i] == ln:
            nb = max(nb, np.int64(np.floor((sh[i] + np.float64(ds[i]) - s0) / width)) + 1)
    low = np.full(nb, np.inf)
    for i in range(sh.size):
        if ins[i] and lane[i] == ln:
            b = np.int64(np.floor((sh[i] + np.float64(ds[i]) - s0) / width))
            if b >= 0 and h[i] < low[b]:
                low[b] = h[i]
    for b in range(nb):
        if not low[b] < np.inf:
            low[b] = np.nan
    return low


# the minimum's refit: the window above the fit (sigma).  Narrower than the
# fits' own 2.5: a higher face 4 sigma above a narrow low element (an edge
# beam 5 cm below the deck, seen by one profile scan, the deck in the scans
# either side) must not come in through its noise tail: at 2.5 sigma 7 % of
# its points do, the fit rises, more come in, and the refit settles between
# the two (+5-7 mm); at 2 sigma 2 %.  A single surface's mean is then 0.06
# sigma low (the upper tail cut), on the safe side.
_REFIT_K_UP = 2.0


class LaneSearch:
    """The per-lane search (part of :class:`arcs.pipeline.clearance.Analyser`).

    Composes the underside fits (:class:`arcs.pipeline.underside.Underside`),
    the road under the lane (:class:`arcs.pipeline.lane_road.LaneRoad`), the
    cross-check (:func:`arcs.pipeline.cross_check.cross_check`) and the lane's
    trust (:func:`arcs.pipeline.lane_trust.lane_trust`).
    """

    def _lane(self, sid, ln, ins, ov, s0, groups):
        o = self.o
        if groups.lane_count(ln) == 0:
            return None
        results = []
        fits = {}
        picks = []
        for k, name in enumerate(self.sensors):
            role = self.roles[name]
            pk, along = self._sensor_points(k, groups, ov)
            ck = groups.lane_sensor(ln, k)
            if ck.size == 0:
                continue
            # candidates: lowest raw clearances (the minimum must be among them)
            ck = _candidates(ck, ov["hq"], ov["v"], o["n_candidates"], o["n_candidates_bin"],
                             o["candidate_bin_m"],
                             also=((o["n_candidates_strip"], o["candidate_strip_m"]),))
            picks.append((k, role, pk, ck, along))
        # every query into a sensor's neighbour index (its own fits, the
        # detail scanner's look at the profile candidates) lies within a fit
        # radius (its own) along the drive of some candidate of this lane: the index
        # holds only the points there (a tunnel's millions need not be sorted
        # for a few hundred queries); the fits see the same neighbours
        c_sh = np.concatenate([ov["sh"][c] for _k, _r, _p, c, _a in picks]) if picks else np.zeros(0)
        for k, role, pk, ck, along in picks:
            pk_fit = pk[along.near(c_sh, self._reach(role))]
            a, se, nn, rms, tree, thin = self._fit_sensor(k, pk_fit, ck, ov)
            fits[k] = (pk, tree, ov["h"][pk_fit])
            good = np.isfinite(a)
            if not good.any():
                continue
            ck, a, se, nn, thin = ck[good], a[good], se[good], nn[good], thin[good]
            results.append((k, role, ck, a, se, nn, thin))
        if not results:
            return None
        # the detail scanner wins where it sees the underside; not where its
        # beams there are all well above the profile scanner's underside (the
        # edge of its fan crosses a pole's side above the bottom the profile
        # scanner saw: it missed the object, as in the cross-check)
        det_k = [r[0] for r in results if r[1] == "detail"]
        rows = []
        for k, role, ck, a, se, _nn, thin in results:
            keep = np.ones(ck.size, bool)
            if role != "detail" and det_k:
                for dk in det_k:
                    _pk, tree, d_h = fits[dk]
                    rs = _opt(o, "fit_rad_s", "detail")
                    rv = _opt(o, "fit_rad_v", "detail")
                    cnt, nb = tree.query_csr(np.c_[ov["sh"][ck] / rs, ov["v"][ck] / rv], 1.0)
                    low = np.full(ck.size, np.inf)
                    has = cnt > 0
                    if has.any():
                        low[has] = np.minimum.reduceat(d_h[nb], (np.cumsum(cnt) - cnt)[has])
                    keep &= (cnt < o["min_fit_pts"]) | (low > a + o["detail_miss_m"])
            rows.append((k, role, ck[keep], ck, a, se, thin))
        # road under the candidates, clearances
        best = None
        per_sensor = {}
        for k, role, ck, ck_all, a_all, se_all, thin_all in rows:
            hr, hse, gap = self.road.at(ov["sh"][ck_all], ov["v"][ck_all])
            clr_all = a_all - hr
            unc_all = self._unc(role, se_all, hse, gap, ov["v"][ck_all] - self._sensor_v(k))
            per_sensor[k] = (ck_all, clr_all, unc_all, gap)
            keep = np.isin(ck_all, ck)
            if keep.any():
                j = np.flatnonzero(keep)[np.argmin(clr_all[keep])]
                if best is None or clr_all[j] < best[1]:
                    best = (k, clr_all[j], unc_all[j], ck_all[j], gap[j], thin_all[j])
        if best is None:
            return None
        k, clr, unc, i, gap, thin_best = best
        name = self.sensors[k]
        # the winner was picked as the lowest of many fits: its own noise is
        # part of why it won.  Refit there over a wider neighbourhood (more
        # independent points dilute the selected noise); keep the lower
        # window so a higher surface nearby still does not count.  Also where
        # its fit had few points (a flat plate's bottom seen by one scan: the
        # lowest of many few-point fits is the most biased), but not at the
        # bottom of a thin object (the wider window holds its side).  The
        # refit starts again from its third lowest point (a first fit that
        # rose onto a higher face beside a narrow element comes back down)
        # with a window only _REFIT_K_UP sigma above the fit
        role = self.roles[name]
        pk, tree, _h = fits[k]
        grow = o["refit_grow"]
        rs, rv = _opt(o, "fit_rad_s", role) * grow, _opt(o, "fit_rad_v", role) * grow
        pn = _near(pk, ov, i, rs, rv, self._trees[("along", k)][1])
        a2, se2, nn2, rms2 = _road.local_fit(ov["sh"][i:i + 1], ov["v"][i:i + 1], ov["sh"][pn],
                                             ov["v"][pn], ov["h"][pn], rs, rv, _opt(o, "sigma", role),
                                             min_n=o["min_fit_pts"], k_up=_REFIT_K_UP)
        if nn2[0] < o["sparse_pts"]:
            se2 = np.hypot(se2, np.nan_to_num(rms2))
        if np.isfinite(a2[0]) and not thin_best:
            hr1, hse1, gap1 = self.road.at(ov["sh"][i:i + 1], ov["v"][i:i + 1])
            clr_refit = float(a2[0] - hr1[0])
            # the wide window found another (higher) surface: the low spot is
            # smaller than the refit neighbourhood; keep the first fit
            if clr_refit <= clr + 2 * unc:
                unc = float(np.hypot(self._unc(role, se2, hse1, gap1,
                                               ov["v"][i:i + 1] - self._sensor_v(k))[0],
                                     0.5 * abs(clr_refit - clr)))
                clr = clr_refit
        hr_i = float(self.road.at(ov["sh"][i:i + 1], ov["v"][i:i + 1])[0][0])
        unc = float(np.hypot(unc, self._blind_road_unc(ov, i)))
        along = {k2: self._sensor_points(k2, groups, ov) for k2 in range(len(self.sensors))
                 if groups.lane_sensor(ln, k2).size}
        scans, widths = lowest_scans(ln, ov, i, clr, hr_i, along, self.sensors, self.roles, self._spacing, o)
        left_v = self._left_v(ov, i)
        entry = dict(lane=int(ln), clearance_m=round(float(clr), 4), uncertainty_m=round(float(unc), 4),
                     chainage_m=round(float(_s_of(ov, i)), 3),
                     from_start_m=round(round(float(_s_of(ov, i)), 3) - round(s0, 3), 3),
                     offset_from_left_border_m=round(float(left_v - ov["v"][i]), 3), sensor=name)
        # cross-check: the other scanner's fit at the same place
        along_k = {k2: self._trees[("along", k2)][1] for k2 in fits}
        cc = cross_check(fits, k, i, clr, ov, self.sensors, self.roles, along_k, self.road, o)
        if cc is not None:
            entry["cross_check"] = cc
        # the clearance profile along the structure (per chainage bin, lowest fitted)
        prof_s, prof_c, prof_k = [], [], []
        for k2, (ck_all, clr_all, _unc_all, _gap_all) in per_sensor.items():
            prof_s.append(_s_of(ov, ck_all))
            prof_c.append(clr_all)
            prof_k.append(np.full(ck_all.size, k2))
        ps, pc, pk_ = np.concatenate(prof_s), np.concatenate(prof_c), np.concatenate(prof_k)
        # raw lane profile over all points (for drawing): lowest quick height per 0.5 m bin
        low = _bin_min(ov["sh"], ov["ds"], ov["hq"], ins, ov["lane"], ln, s0, 0.5)
        lane_det = dict(lane=int(ln), profile_chainage_m=s0 + 0.5 * (np.arange(low.size) + 0.5),
                        profile_raw_clearance_m=low, fit_chainage_m=ps, fit_clearance_m=pc,
                        fit_sensor=pk_, min_chainage_m=float(_s_of(ov, i)),
                        min_offset_m=float(left_v - ov["v"][i]), min_clearance_m=float(clr),
                        min_sensor=name, min_sh_m=float(ov["sh"][i]), min_v_m=float(ov["v"][i]),
                        min_h_m=float(ov["h"][i]), min_underside_h_m=float(clr) + hr_i,
                        min_scans=scans, min_width_m=widths,
                        lane_scans=lane_scans(ln, ov, along, self.sensors, self._spacing),
                        min_road_top_h_m=self.road.top(ov["sh"][i], ln, hr_i))
        seen = self.road.seen(ov["sh"][i], ln)
        entry["road_seen"] = seen
        # a boundary of this lane that the profile scanner never saw (it lay
        # in the blind sector under the vehicle) was inferred from the lane width
        lm = self.lane_model
        r = lm.row(np.array([ov["sh"][i]]))[0]
        if ln < lm.inferred.shape[1] and (lm.inferred[r, ln - 1] or lm.inferred[r, ln]):
            entry["boundary_inferred"] = True
        lane_trust(entry, ln, r, lm, o, bool(getattr(self.session, "road", None)), self.unseen_sides or ())
        return entry, lane_det, seen

    def _blind_road_unc(self, ov, i) -> float:
        """The road's unseen shape under point i (m, 1 sigma): where no
        scanned road point lies within road_blind_gap_m (the blind sector
        under the vehicle), the road there comes from the wheel contacts,
        which ride in the ruts, and from across the sector: a crown's crest
        or the ruts' rims between them are higher than that and nothing
        seen tells by how much (road_blind_m); 0 over scanned road."""
        o = self.o
        tree = getattr(self.road, "seen_tree", None)
        gap = float(tree.query([[ov["sh"][i], ov["v"][i]]])[0][0]) if tree is not None else np.inf
        return float(o["road_blind_m"]) if gap > o["road_blind_gap_m"] else 0.0

    def _unc(self, role, se_fit, se_road, gap, lever_v):
        o = self.o
        calib = np.hypot(_opt(o, "calib_m", role), _opt(o, "calib_rad", role) * np.abs(lever_v))
        unseen = o["road_unseen_per_m"] * np.maximum(gap - 0.3, 0.0)
        return np.sqrt(se_fit ** 2 + se_road ** 2 + calib ** 2 + unseen ** 2)
