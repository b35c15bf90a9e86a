"""Lane lines from remission, tracked along the drive.

Stage one (paper section 3, Eq. 9-10): along each profile scan, the
Remission Value Ratio of consecutive road points,
``RVR_i = (R_{i+1} - R_i) / R_i``, is large and positive at the rising edge
of a painted line and negative at its falling edge.  A ratio of
*neighbouring* points is independent of the range-dependent fall-off of the
remission (farther paint is dimmer but still brighter than the asphalt next
to it), so far lines are found with the same threshold as near ones.

Stage two rejects distractors: a candidate is a rising edge followed by a
falling edge no wider than a line (``max_width_m``); candidates are then
tracked along the drive and a track must persist (hits and length) and keep
the lane-width spacing to the other lines (distance selector, Eq. 11:
``n W - delta <= |c_i - c_j| <= n W + delta`` with ``W = 3.5 m``).

Tracking is in the road's frame, not the vehicle's: every line ``k`` has a
fixed offset ``c_k`` across the road, and the vehicle's lateral offset
``d(s)`` relative to the road is the common mode of all lines seen in a scan
(``v_obs = c_k - d``).  A lane change moves ``d``, not the lines.  Lines
persist while unseen in the profile scanner's blind sector under the
vehicle and through the gaps of dashed separators (about 9 m); a line the
scanner should see but does not for ``die_m`` ends.  Lines never seen are
never invented: with no separator painted the road is one lane.

The causal tracker only associates; the road frame comes from the whole
drive at once (:func:`_bundle`, least squares over the hits of every line
with a smooth ``d``).  With one line in view a local estimate of ``d``
cannot tell the vehicle's drift from the line's, and the lines hidden under
the vehicle would come back displaced after the next lane change; the joint
solution carries the frame across each lane change on the lines seen
together in it.  A line the tracker lost and started again is one line
(stage two joins the pieces).
"""

from __future__ import annotations

import math
import warnings

import numpy as np
from numba import njit

__all__ = ["line_candidates", "track_lines", "LaneModel", "SOURCE_NAMES"]

# where a lane boundary comes from (LaneModel.source)
SRC_NONE, SRC_LINE, SRC_EDGE, SRC_WIDTH, SRC_FACTS, SRC_WALL = 0, 1, 2, 3, 4, 5
SOURCE_NAMES = {SRC_LINE: "line", SRC_EDGE: "road_edge", SRC_WIDTH: "lane_width",
                SRC_FACTS: "road_facts", SRC_WALL: "beside_road"}


def line_candidates(v, sh, rem, road, *, rvr: float = 0.5, max_width_m: float = 0.35,
                    max_step_m: float = 0.6, max_run: int = 12, rvr_far: float = 0.4,
                    far_step_m: float = 0.12):
    """Stage one: painted-line candidates in profile scans.

    Parameters
    ----------
    v, sh : (S, B) float64
        Lateral offset (m, left +) and chainage of every beam.
    rem : (S, B) float
        Remission (any unit: only ratios are used).
    road : (S, B) bool
        Road points.
    rvr : float
        RVR threshold of an edge (Eq. 10): rising ``RVR > rvr``, falling
        ``RVR < -rvr / (1 + rvr)`` (the same ratio downwards).
    max_width_m : float
        Widest line accepted, between the edge mid-points, m.
    max_step_m : float
        Consecutive road points farther apart than this are not neighbours
        (the blind sector, an occlusion).
    max_run : int
        Most beams inside one line (near the scanner a line spans several).
    rvr_far, far_step_m : where beams are farther apart than ``far_step_m``
        on the road, a local remission peak ``rvr_far`` above the points two
        beams away is a candidate too (footprint wider than the line).

    Returns
    -------
    cand : dict of (C,) arrays
        ``scan`` (row), ``v``, ``sh``, ``width``, ``contrast`` of every
        candidate, ordered by scan.
    marking : (S, B) bool
        Road points inside a candidate (class 3).
    """
    S, B = road.shape
    si, bi = np.nonzero(road)                       # row-major: by scan, then beam
    marking = np.zeros((S, B), bool)
    empty = dict(scan=np.zeros(0, int), v=np.zeros(0), sh=np.zeros(0),
                 width=np.zeros(0), contrast=np.zeros(0))
    if si.size < 3:
        return empty, marking
    r = np.maximum(rem[si, bi].astype(float), 1e-6)
    vv = v[si, bi]
    ss = sh[si, bi]
    same = (si[1:] == si[:-1]) & (np.abs(vv[1:] - vv[:-1]) < max_step_m)
    ratio = (r[1:] - r[:-1]) / r[:-1]               # Eq. 9, pair i = points (i, i+1)
    rise = np.nonzero(same & (ratio > rvr))[0]
    fall = np.nonzero(same & (ratio < -rvr / (1 + rvr)))[0]
    if rise.size == 0 or fall.size == 0:
        return empty, marking
    # each rising edge pairs with the next falling edge
    j = np.searchsorted(fall, rise, side="left")
    okj = j < fall.size
    rise, fall_j = rise[okj], fall[j[okj]]
    # no break in neighbourhood between the two edges (same scan, no gap)
    breaks = np.r_[0, np.cumsum(~same)]
    ok = (breaks[fall_j] == breaks[rise]) & (fall_j - rise <= max_run)
    # several rises before one fall: keep the last (closest) rise
    last_rise = np.r_[fall_j[1:] != fall_j[:-1], True]
    ok &= last_rise
    rise, fall_j = rise[ok], fall_j[ok]
    v_rise = 0.5 * (vv[rise] + vv[rise + 1])
    v_fall = 0.5 * (vv[fall_j] + vv[fall_j + 1])
    width = np.abs(v_fall - v_rise)
    # contrast: mean of the run against the points outside both edges
    cs = np.r_[0.0, np.cumsum(r)]
    run_mean = (cs[fall_j + 1] - cs[rise + 1]) / (fall_j - rise)
    bg = 0.5 * (r[rise] + r[fall_j + 1])
    contrast = run_mean / bg
    keep = (width <= max_width_m) & (contrast > 1 + rvr)
    rise, fall_j, bg = rise[keep], fall_j[keep], bg[keep]
    # centre: background-subtracted remission centroid of the run and its two
    # dark neighbours (a beam footprint half on the paint is half as bright:
    # the centroid resolves the line to a fraction of the beam spacing)
    wsum = np.zeros(rise.size)
    vsum = np.zeros(rise.size)
    # background: linear across the run between the two dark points (the
    # asphalt's remission falls with range, a flat background would pull
    # the centroid towards the scanner)
    ra, rb = r[rise], r[fall_j + 1]
    va, vb = vv[rise], vv[fall_j + 1]
    for off in range(0, 2 + int(max_run)):      # run lengths are a few beams
        k = rise + off
        ok_k = k <= fall_j + 1
        kk = np.minimum(k, si.size - 1)
        f = np.clip((vv[kk] - va) / np.where(vb != va, vb - va, 1.0), 0.0, 1.0)
        wk = np.where(ok_k, np.maximum(r[kk] - (ra + f * (rb - ra)), 0.0), 0.0)
        wsum += wk
        vsum += wk * vv[kk]
    centre = np.where(wsum > 0, vsum / np.maximum(wsum, 1e-12), 0.5 * (v_rise[keep] + v_fall[keep]))
    # marking mask: points rise+1 .. fall_j
    diff = np.zeros(si.size + 1, int)
    np.add.at(diff, rise + 1, 1)
    np.add.at(diff, fall_j + 1, -1)
    inside = np.cumsum(diff)[:-1] > 0
    # far away the beam footprint on the road (8 mm + 15 mrad x range, paper
    # Eq. 1, stretched by the grazing incidence) is wider than the line and
    # than the beam spacing: the paint brightens two or three neighbours a
    # little each and no consecutive ratio passes.  There a line is a local
    # peak that stands above the points two beams away on both sides.
    pk = np.zeros(si.size, bool)
    if si.size >= 5:
        i = np.arange(2, si.size - 2)
        same2 = (si[i - 2] == si[i]) & (si[i + 2] == si[i]) & (np.abs(vv[i + 2] - vv[i - 2]) < 2 * max_step_m)
        far = np.abs(vv[i + 1] - vv[i - 1]) > far_step_m
        peak = (r[i] >= r[i - 1]) & (r[i] > r[i + 1])
        bg2 = 0.5 * (r[i - 2] + r[i + 2])
        rat = r[i] / bg2
        okp = same2 & far & peak & (rat > 1 + rvr_far) & ~inside[i] & ~inside[i - 1] & ~inside[i + 1]
        pk[i[okp]] = True
    pi = np.flatnonzero(pk)
    bgp = 0.5 * (r[pi - 2] + r[pi + 2]) if pi.size else np.zeros(0)
    wsum = np.zeros(pi.size)
    vsum = np.zeros(pi.size)
    for off in (-1, 0, 1):
        f = (vv[pi + off] - vv[pi - 2]) / np.where(vv[pi + 2] != vv[pi - 2], vv[pi + 2] - vv[pi - 2], 1.0)
        bgl = r[pi - 2] + np.clip(f, 0, 1) * (r[pi + 2] - r[pi - 2])     # linear background
        wk = np.maximum(r[pi + off] - bgl, 0.0)
        wsum += wk
        vsum += wk * vv[pi + off]
    c_far = np.where(wsum > 0, vsum / np.maximum(wsum, 1e-12), vv[pi]) if pi.size else np.zeros(0)
    inside[pi] = True
    marking[si[inside], bi[inside]] = True
    cand = dict(scan=np.r_[si[rise + 1], si[pi]], v=np.r_[centre, c_far],
                sh=np.r_[0.5 * (ss[rise + 1] + ss[fall_j]), ss[pi]],
                width=np.r_[width[keep], np.abs(vv[pi + 1] - vv[pi - 1]) / 2 if pi.size else np.zeros(0)],
                contrast=np.r_[contrast[keep], r[pi] / bgp if pi.size else np.zeros(0)])
    o = np.argsort(cand["scan"], kind="stable")
    cand = {k: a[o] for k, a in cand.items()}
    return cand, marking


@njit(cache=True)
def _track(sc_s, sc_vis_lo, sc_vis_hi, sc_blind_lo, sc_blind_hi, c_scan, c_v,
           gate, gain, beta, alpha, die_m, max_tracks):
    """Sequential line tracker over cross-sections (numba).

    sc_*: per cross-section chainage, visible road interval [lo, hi] and the
    blind interval [blind_lo, blind_hi] (m, lateral).  c_scan (sorted) /
    c_v: candidates.  Returns per cross-section predicted v of every track
    (n_sc, max_tracks) NaN when not alive, the track of every candidate, d.
    """
    n_sc = sc_s.size
    out = np.full((n_sc, max_tracks), np.nan)
    dh = np.zeros(n_sc)
    conf = np.zeros((n_sc, max_tracks), np.bool_)
    cand_track = np.full(c_v.size, -1, np.int64)
    c = np.zeros(max_tracks)
    alive = np.zeros(max_tracks, np.bool_)
    last = np.zeros(max_tracks)
    d = 0.0
    ddot = 0.0          # lateral drift of the vehicle against the road, m per m
    s_prev = sc_s[0] if n_sc else 0.0
    k0 = 0
    for i in range(n_sc):
        s = sc_s[i]
        # alpha-beta prediction of the common mode (a lane change is smooth)
        ds = s - s_prev
        d += ddot * ds
        # unobserved, the drift decays: the vehicle mostly drives parallel
        # to the lines (e-folding length 15 m)
        ddot *= math.exp(-abs(ds) / 15.0)
        s_prev = s
        k1 = k0
        while k1 < c_scan.size and c_scan[k1] == i:
            k1 += 1
        # association: greedy nearest pairs
        nc = k1 - k0
        used_c = np.zeros(nc, np.bool_)
        used_t = np.zeros(max_tracks, np.bool_)
        innov = np.zeros(max(nc, 1))
        innov_n = 0
        for _ in range(nc):
            best = gate
            bc = -1
            bt = -1
            for a in range(nc):
                if used_c[a]:
                    continue
                for t in range(max_tracks):
                    if not alive[t] or used_t[t]:
                        continue
                    e = abs(c_v[k0 + a] - (c[t] - d))
                    if e < best:
                        best = e
                        bc = a
                        bt = t
            if bc < 0:
                break
            used_c[bc] = True
            used_t[bt] = True
            cand_track[k0 + bc] = bt
            e = c_v[k0 + bc] - (c[bt] - d)
            if abs(e) < 0.6 * gate:     # a far association moves its line, not d
                innov[innov_n] = e
                innov_n += 1
        if innov_n > 0:
            e = np.median(innov[:innov_n])
            d -= gain * e
            if ds > 1e-3:
                ddot -= beta * e / max(ds, 0.05)
            ddot = min(max(ddot, -0.15), 0.15)
        for a in range(nc):
            t = cand_track[k0 + a]
            if t >= 0:
                c[t] += alpha * (c_v[k0 + a] + d - c[t])
                last[t] = s
        # new tracks
        for a in range(nc):
            if used_c[a]:
                continue
            for t in range(max_tracks):
                if not alive[t]:
                    alive[t] = True
                    c[t] = c_v[k0 + a] + d
                    last[t] = s
                    cand_track[k0 + a] = t
                    used_t[t] = True
                    break
        # two tracks on one line: keep the older (lower id)
        for t in range(max_tracks):
            if not alive[t]:
                continue
            for u in range(t + 1, max_tracks):
                if alive[u] and abs(c[u] - c[t]) < 0.5 * gate:
                    alive[u] = False
        # ageing: a line the scanner cannot see here (blind sector under the
        # vehicle, beyond the seen road) persists; a visible one unseen for
        # die_m has ended
        for t in range(max_tracks):
            if not alive[t]:
                continue
            vp = c[t] - d
            visible = (vp >= sc_vis_lo[i]) and (vp <= sc_vis_hi[i]) and not (
                vp > sc_blind_lo[i] and vp < sc_blind_hi[i])
            if used_t[t] or not visible:
                last[t] = s
                conf[i, t] = True
            if s - last[t] > die_m:
                alive[t] = False
                continue
            out[i, t] = vp
        dh[i] = d
        k0 = k1
    return out, conf, cand_track, dh


@njit(cache=True)
def _back_start(sc_s, vis, a, die_m):
    """Earliest cross-section a line first hit at ``a`` persists back to:
    walking back, invisible stretches confirm it, a visible stretch longer
    than ``die_m`` without a hit ends it."""
    i0 = a
    seen_vis = 0.0
    for i in range(a - 1, -1, -1):
        if vis[i]:
            seen_vis += sc_s[i + 1] - sc_s[i]
            if seen_vis > die_m:
                break
        else:
            seen_vis = 0.0
            i0 = i
    return i0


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


def track_lines(sc_sh, vis_lo, vis_hi, blind_lo, blind_hi, cand, *, gate_m: float = 0.35,
                gain: float = 0.8, beta: float = 0.03, alpha: float = 0.05, die_m: float = 40.0,
                min_hits: int = 6, min_len_m: float = 2.0, lane_w_m: float = 3.5,
                delta_m: float = 0.6, ext_m: float = 12.0, edge_tol_m: float = 1.0,
                max_tracks: int = 64, infer_hidden: bool = True, straddle_m: float = 0.8,
                straddle_len_m: float = 30.0, straddle_core_m: float = 0.2, core_win_m: float = 6.0, core_frac: float = 0.05,
                core_tol_m: float = 0.05, core_min: int = 2,
                unseen: tuple = ()) -> LaneModel:
    """Track line candidates along the drive and give every cross-section
    its lane boundaries.

    Parameters
    ----------
    sc_sh : (n,) chainage of each profile cross-section, in time order (m).
    vis_lo, vis_hi : (n,) lateral extent of the road the scanner saw (m);
        NaN when no road was seen.
    blind_lo, blind_hi : (n,) lateral extent of the blind sector (m).
    cand : dict from :func:`line_candidates` with ``scan`` = cross-section index.
    gate_m : association gate (m).  gain / alpha: update gains of the
        vehicle's lateral offset and of a line's offset.
    die_m : a visible line unseen this long ends (m).
    min_hits, min_len_m : a track shorter than this is a distractor.
    core_win_m, core_frac, core_tol_m, core_min : a track is a line
        between hits that agree across the road to core_tol_m with hits of
        the track within +-core_win_m (at least core_min of them and
        core_frac of the cross-sections there, counting themselves): the
        dashes of a faded separator do, seams now and then within the gate
        do not (:func:`_line_pieces`).
    lane_w_m, delta_m : distance selector, Eq. 11.
    straddle_core_m : a line drawn this close to the vehicle's centre counts
        as in view (:func:`_support_pieces`): nobody drives along on a line.
    ext_m : how far before its first (after its last) detection a line is
        drawn (half the dash period and more).
    edge_tol_m : the outermost line is the road's edge line when it lies
        within this distance of the road edge; otherwise the road edge is
        the border.
    unseen : sides of the road ("left", "right") the scanner's mounting
        cannot see (:func:`arcs.pipeline.clearance.unseen_road_sides`): where
        the seen road ends there is no road edge, and the border of the
        vehicle's lane on that side is inferred at the lane width.
    """
    sc_sh = np.asarray(sc_sh, float)
    blind_lo = np.asarray(blind_lo, float)
    blind_hi = np.asarray(blind_hi, float)
    n = sc_sh.size
    order = np.argsort(cand["scan"], kind="stable")
    c_scan = cand["scan"][order].astype(np.int64)
    c_v = cand["v"][order].astype(float)
    vlo = np.where(np.isfinite(vis_lo), vis_lo, 0.0)
    vhi = np.where(np.isfinite(vis_hi), vis_hi, 0.0)
    out, conf, ctrack, dhist = _track(np.asarray(sc_sh, float), vlo, vhi,
                               np.asarray(blind_lo, float), np.asarray(blind_hi, float),
                               c_scan, c_v, gate_m, gain, beta, alpha, die_m, max_tracks)
    # a track id is reused after a line ends: split into segments of life.
    # A track also lives on scattered hits (a seam, a patch edge now and
    # then within the gate): a line runs between hits that agree with their
    # neighbours across the road, and a segment is split where its line
    # was in view for die_m without one
    s_mono = np.maximum.accumulate(sc_sh)
    segs = []
    alive = np.isfinite(out)
    for t in range(max_tracks):
        col = alive[:, t]
        if not col.any():
            continue
        edges = np.flatnonzero(np.diff(np.r_[0, col.astype(int), 0]))
        hits_t = np.flatnonzero(ctrack == t)
        vp = out[:, t]
        with np.errstate(invalid="ignore"):
            vis_t = (vp >= vlo) & (vp <= vhi) & ~((vp > blind_lo) & (vp < blind_hi))
        seen_m = np.r_[0.0, np.cumsum(np.where(vis_t[1:], np.diff(s_mono), 0.0))]
        for a, b in zip(edges[::2], edges[1::2], strict=False):
            hk = hits_t[(c_scan[hits_t] >= a) & (c_scan[hits_t] < b)]
            for piece in _line_pieces(hk, c_scan, c_v, dhist, s_mono, seen_m, core_win_m,
                                       core_frac, core_tol_m, core_min, die_m):
                if piece.size < min_hits or (s_mono[c_scan[piece[-1]]] - s_mono[c_scan[piece[0]]]
                                             < min_len_m):
                    continue
                # a piece lives from its first core hit to die_m in view
                # after its last one (the tracker's own rule)
                x0, x1 = int(c_scan[piece[0]]), int(c_scan[piece[-1]])
                b1 = min(b, max(int(np.searchsorted(seen_m, seen_m[x1] + die_m, side="right")), x1 + 1))
                segs.append((t, x0, b1, piece))
    # the tracker is causal and lags in a lane change, and with one line in
    # view its d drifts unobserved; with the whole drive at hand, solve
    # v_obs = c_line - d(s) for the vehicle's lateral offset d and each
    # segment's road-fixed offset jointly
    d = _bundle(segs, c_scan, c_v, sc_sh, dhist)
    lines = []
    for t, a, b, hk in segs:
        xi = c_scan[hk]
        o = c_v[hk] + d[xi]
        # a line's offset on the road may drift slowly (lane widening):
        # running median over its hits
        oc = rolling_median(o, 31)
        s_hit = sc_sh[xi]
        conf_idx = np.flatnonzero(conf[a:b, t])
        hi_i = a + (conf_idx[-1] if conf_idx.size else xi[-1] - a)
        hi_s = max(s_hit[-1], sc_sh[hi_i]) + ext_m
        lo_s = s_hit[0] - ext_m
        c_all = np.interp(sc_sh, s_hit, oc)
        vp = c_all - d
        # before its first hit the line persists backwards too, while the
        # scanner could not have seen it (same rule as forwards)
        vis = (vp >= vlo) & (vp <= vhi) & ~((vp > blind_lo) & (vp < blind_hi))
        i0 = _back_start(sc_sh, vis, a, die_m)
        if i0 < a:
            lo_s = min(lo_s, sc_sh[i0] - ext_m)
        # drawn ext_m beyond its first and last hits even where the tracker's
        # life of it ends sooner (a line lost and started again by another
        # track, which extends it in stage two, leaves no gap between them)
        w0 = min(i0, a, int(np.searchsorted(s_mono, lo_s, side="left")))
        w1 = max(b, int(np.searchsorted(s_mono, hi_s, side="right")))
        vals = np.where((sc_sh[w0:w1] >= lo_s) & (sc_sh[w0:w1] <= hi_s), vp[w0:w1], np.nan)
        # held as its window of cross-sections (NaN outside it): a survey
        # hour has ~10^5 cross-sections and hundreds of line segments
        f = np.flatnonzero(np.isfinite(vals))
        if f.size:
            lines += _support_pieces(w0 + int(f[0]), vals[f[0]:f[-1] + 1], c_scan, c_v, s_mono, vlo,
                                     vhi, blind_lo, blind_hi, min_hits=min_hits, ext_m=ext_m,
                                     die_m=die_m, straddle_m=straddle_core_m,
                                     straddle_len_m=straddle_len_m)
    dhist = d
    # stage two: distance selector (Eq. 11) against stronger lines
    # (compared where both windows overlap: elsewhere one of them is NaN)
    # A segment on the same place as a stronger one is the same line (the
    # tracker lost it and started it again): it extends that line
    lines.sort(key=lambda x: -x[0])
    acc = []
    for line in lines:
        line = _select(line, acc, gate_m, lane_w_m, delta_m)
        if line is None:
            continue
        # join every accepted piece of the same line (the first one's values
        # win over the new piece's; the joined line may reach further pieces)
        new = True
        q = 0
        while q < len(acc):
            sep = _overlap_sep(line[1], line[2], acc[q][1], acc[q][2])
            if sep is not None and sep <= gate_m:
                line = _merge_line(acc.pop(q), line) if new else _merge_line(line, acc.pop(q))
                new, q = False, 0
                continue
            q += 1
        acc.append(line)
    acc = [a for a in acc if np.isfinite(a[2]).sum() >= 2]
    L = max(len(acc), 1)
    M = np.full((n, L), np.nan)
    for k, (_, w0, vals, _ev) in enumerate(acc):
        M[w0:w0 + vals.size, k] = vals
    M = -np.sort(-M, axis=1)          # NaN last, left (largest v) first
    # borders: the outermost lines; the road edge only where no line is seen
    # on that side of the vehicle (an endless verge has no edge to find)
    with np.errstate(invalid="ignore"):
        first = M[:, 0]
        n_l = np.sum(np.isfinite(M), axis=1)
        last = M[np.arange(n), np.maximum(n_l - 1, 0)]
    le, re = _smooth_edges(vis_hi), _smooth_edges(vis_lo)
    # with one line only, its side of the vehicle (v = 0) says which border it is
    left_is_line = np.isfinite(first) & (first > 0)
    right_is_line = np.isfinite(last) & (last < 0)
    # no line ever seen on one side of the vehicle: the border of the lane
    # the vehicle drives in lies in the blind sector under it.  Infer it at
    # the lane width (Eq. 11) from the nearest line on the other side, just
    # beyond the wheels; the road edge only when no line is seen at all.
    hid_l = hid_r = np.full(n, np.nan)
    if infer_hidden:
        with np.errstate(invalid="ignore"):
            near_r = _nanmax_rows(np.where(M < 0, M, np.nan)) if M.size else np.full(n, np.nan)
            near_l = -_nanmax_rows(np.where(M > 0, -M, np.nan)) if M.size else np.full(n, np.nan)
            # on a side the scanner cannot see, from the other side's border
            # where no line is seen there either
            if "left" in unseen:
                near_r = np.where(np.isfinite(near_r), near_r, re)
            if "right" in unseen:
                near_l = np.where(np.isfinite(near_l), near_l, le)
            k = np.ceil((straddle_m - near_r) / lane_w_m)
            hid_l = near_r + k * lane_w_m
            hid_l = np.where(~left_is_line & (("left" in unseen) | (hid_l < blind_hi + 0.1)), hid_l, np.nan)
            k = np.ceil((near_l + straddle_m) / lane_w_m)
            hid_r = near_l - k * lane_w_m
            hid_r = np.where(~right_is_line & (("right" in unseen) | (hid_r > blind_lo - 0.1)), hid_r, np.nan)
    # where the scanner cannot see, the seen road's end is not the road's edge
    if "left" in unseen:
        le = np.full(n, np.nan)
    if "right" in unseen:
        re = np.full(n, np.nan)
    left_col = np.where(left_is_line, np.nan, np.where(np.isfinite(hid_l), hid_l, le))
    right_col = np.where(right_is_line, np.nan, np.where(np.isfinite(hid_r), hid_r, re))
    B = np.concatenate([left_col[:, None], M, right_col[:, None]], axis=1)
    src = np.full(B.shape, SRC_LINE, np.int8)
    src[:, 0] = np.where(np.isfinite(hid_l) & ~left_is_line, SRC_WIDTH, SRC_EDGE)
    src[:, -1] = np.where(np.isfinite(hid_r) & ~right_is_line, SRC_WIDTH, SRC_EDGE)
    o = np.argsort(np.where(np.isfinite(B), -B, np.inf), axis=1, kind="stable")
    B = np.take_along_axis(B, o, axis=1)
    src = np.take_along_axis(src, o, axis=1)
    if infer_hidden:
        H = _hidden_separators(B, dhist, vlo, vhi, blind_lo, blind_hi, sc_sh, lane_w_m, delta_m,
                               die_m, straddle_m, straddle_len_m)
        if H.shape[1]:
            B = np.concatenate([B, H], axis=1)
            src = np.concatenate([src, np.full(H.shape, SRC_WIDTH, np.int8)], axis=1)
            o = np.argsort(np.where(np.isfinite(B), -B, np.inf), axis=1, kind="stable")
            B = np.take_along_axis(B, o, axis=1)
            src = np.take_along_axis(src, o, axis=1)
    src = np.where(np.isfinite(B), src, SRC_NONE).astype(np.int8)
    # every row holds its finite values first: the columns past the widest
    # row are NaN throughout (a long drive accepts many line segments, a
    # cross-section crosses a few of them)
    wb = max(int(np.max(np.sum(np.isfinite(B), axis=1), initial=0)), 1)
    wm = max(int(np.max(np.sum(np.isfinite(M), axis=1), initial=0)), 1)
    B, src, M = B[:, :wb].copy(), src[:, :wb].copy(), M[:, :wm].copy()
    lm = LaneModel(sc_sh, B, M, le, re)
    lm.source = src
    lm.d = dhist
    return lm


@njit(cache=True)
def _ever_visible(c, valid, dh, vlo, vhi, blo, bhi, sc_s, win_m):
    """For each cross-section i: was the road-fixed place c[i] inside the
    scanned road (outside the blind sector) at any cross-section within
    +-win_m of chainage?"""
    n = c.size
    out = np.zeros(n, np.bool_)
    for i in range(n):
        if not valid[i]:
            continue
        for step in (-1, 1):
            m = i
            while 0 <= m < n and abs(sc_s[m] - sc_s[i]) <= win_m:
                vp = c[i] - dh[m]
                if vp >= vlo[m] + 0.1 and vp <= vhi[m] - 0.1 and not (
                        vp > blo[m] - 0.3 and vp < bhi[m] + 0.3):
                    out[i] = True
                    break
                m += step
            if out[i]:
                break
    return out


def _hidden_separators(B, dh, vlo, vhi, blo, bhi, sc_sh, W, delta, die_m, straddle_m, straddle_len_m):
    """Separators the profile scanner could never see.

    The scanner's blind sector straight down hides the lines of the lane
    the vehicle drives in; a separator that only ever lay under the vehicle
    was never measured.  Between two adjacent boundaries whose distance
    fits ``n >= 2`` lanes (distance selector, Eq. 11) the ``n - 1`` lines at
    equal spacing are inferred *only* where that place of the road was never
    in view (a place that was scanned and showed no paint has no separator),
    and only if the vehicle did not drive along it (a driver does not
    straddle a lane line for ``straddle_len_m``).  Returns (n, k) inferred
    offsets (path frame), NaN elsewhere.
    """
    n, L = B.shape
    cols = []
    for k in range(L - 1):                      # pairs of boundaries (a few)
        b0, b1 = B[:, k], B[:, k + 1]
        g = b0 - b1
        with np.errstate(invalid="ignore"):
            nn = np.where(np.isfinite(g), np.round(g / W), 0)
            fits = (nn >= 2) & (np.abs(g - nn * W) <= delta * nn)
        if not fits.any():
            continue
        for j in range(1, int(nn[fits].max())):
            v = np.where(fits & (j < nn), b0 - j * g / np.maximum(nn, 1), np.nan)
            valid = np.isfinite(v)
            c = np.where(valid, v + dh, 0.0)
            seen = _ever_visible(c, valid, dh, vlo, vhi, blo, bhi, sc_sh, die_m)
            hid = valid & ~seen
            # runs of hidden candidates; reject a run the vehicle drove along
            edges = np.flatnonzero(np.diff(np.r_[0, hid.astype(int), 0]))
            keep = np.zeros(n, bool)
            for a, e in zip(edges[::2], edges[1::2], strict=True):
                under = np.abs(v[a:e]) < straddle_m
                longest = _longest_run(sc_sh[a:e], under)
                if longest < straddle_len_m:
                    keep[a:e] = True
            if keep.any():
                cols.append(np.where(keep, v, np.nan))
    return np.stack(cols, axis=1) if cols else np.zeros((n, 0))


def _longest_run(s, m):
    """Longest chainage stretch (m) over which the mask ``m`` holds."""
    if not m.any():
        return 0.0
    edges = np.flatnonzero(np.diff(np.r_[0, m.astype(int), 0]))
    a, e = edges[::2], edges[1::2] - 1
    return float(np.max(s[e] - s[a]))


def _support_pieces(w0, vals, c_scan, c_v, s_mono, vlo, vhi, blo, bhi, *, tol_m: float = 0.08,
                    flank_m: tuple = (0.2, 0.5), win_m: float = 15.0, contrast: float = 3.0,
                    min_in: int = 5, min_hits: int = 6, ext_m: float = 12.0, die_m: float = 40.0,
                    straddle_m: float = 0.4, straddle_len_m: float = 30.0):
    """The pieces of a drawn line (window of cross-sections from ``w0``,
    path-frame offsets ``vals``) that the candidates support: (hits, w0,
    vals) each.

    A painted line is a ridge of candidates across the road: within
    ``tol_m`` of it there are ``contrast`` times more candidates per metre
    of width than in the bands ``flank_m`` either side of it (over
    +-``win_m`` of chainage), and more than three standard deviations of
    the flanks' count (at least ``min_in``).  A textured verge or a gravel shoulder gives
    candidates everywhere and no ridge: a track that wandered over them is
    no line, however many hits it collected.  A cross-section supports the
    line where it holds a candidate on it and the ridge stands there.

    The line is drawn up to ``die_m`` of chainage in view from its
    supports (the tracker's own rule: dashes, faded paint, a line first
    seen just after a lane change that carried it from under the vehicle).  Not in view (the blind sector, beyond the seen
    road) the line persists; under the vehicle (within ``straddle_m``) for
    more than ``straddle_len_m`` it counts as in view: a lane change
    crosses a line in a few metres and a driver does not straddle one, so a
    line drawn there all along with no support is a line carried on with a
    wrong lateral offset of the vehicle (before a lane change), not a line.
    """
    n = vals.size
    if n == 0:
        return []
    ka, kb = np.searchsorted(c_scan, [w0, w0 + n])
    cx = c_scan[ka:kb] - w0
    with np.errstate(invalid="ignore"):
        dv = np.abs(c_v[ka:kb] - vals[cx])
        on = dv <= tol_m
        side = (dv >= flank_m[0]) & (dv <= flank_m[1])
    inb = np.bincount(cx[on], minlength=n)
    fl = np.bincount(cx[side], minlength=n)
    s = s_mono[w0:w0 + n]
    ci, cf = np.r_[0, np.cumsum(inb)], np.r_[0, np.cumsum(fl)]
    lo = np.searchsorted(s, s - win_m, side="left")
    hi = np.searchsorted(s, s + win_m, side="right")
    n_on = ci[hi] - ci[lo]
    n_bg = (cf[hi] - cf[lo]) * tol_m / (flank_m[1] - flank_m[0])    # same width as the band
    # a ridge, not a fluctuation of the verge's candidates (3 of their sigma)
    supp = (inb > 0) & (n_on >= np.maximum(min_in, contrast * n_bg + 3.0 * np.sqrt(n_bg)))
    if not supp.any():
        return []
    x = slice(w0, w0 + n)
    with np.errstate(invalid="ignore"):
        view = ((vals >= vlo[x] + 0.1) & (vals <= vhi[x] - 0.1)
                & ~((vals > blo[x] - 0.1) & (vals < bhi[x] + 0.1)))
        under = np.abs(vals) < straddle_m
    # under the vehicle longer than a lane change takes to cross a line
    ue = np.flatnonzero(np.diff(np.r_[0, under.astype(int), 0]))
    for a, b in zip(ue[::2], ue[1::2], strict=True):
        if s[b - 1] - s[a] > straddle_len_m:
            view[a:b] = True
    seen = np.r_[0.0, np.cumsum(np.where(view[1:], np.diff(s), 0.0))]
    idx = np.arange(n)
    prev = np.maximum.accumulate(np.where(supp, idx, -1))
    nxt = np.minimum.accumulate(np.where(supp, idx, n)[::-1])[::-1]
    d_prev = np.where(prev >= 0, seen - seen[np.maximum(prev, 0)], np.inf)
    d_next = np.where(nxt < n, seen[np.minimum(nxt, n - 1)] - seen, np.inf)
    keep = np.isfinite(vals) & (np.minimum(d_prev, d_next) <= die_m)
    # evidence: within ext_m of chainage of a support (seen or not)
    sp = np.flatnonzero(supp)
    j = np.clip(np.searchsorted(s[sp], s), 1, sp.size - 1) if sp.size > 1 else np.zeros(n, int)
    near = np.minimum(np.abs(s - s[sp[np.maximum(j - 1, 0)]]), np.abs(s - s[sp[np.minimum(j, sp.size - 1)]]))
    evid = near <= ext_m
    edges = np.flatnonzero(np.diff(np.r_[0, keep.astype(int), 0]))
    out = []
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        hits = int(np.sum(inb[a:b][supp[a:b]]))
        if hits >= min_hits:
            out.append((hits, w0 + int(a), vals[a:b].copy(), evid[a:b].copy()))
    return out


def _overlap_sep(w0, vals, u0, other):
    """Median distance of two lines (windows of cross-sections starting at
    ``w0`` and ``u0``, NaN where absent) where both are drawn; None where
    they share fewer than 3 cross-sections."""
    lo, hi = max(w0, u0), min(w0 + vals.size, u0 + other.size)
    if hi - lo < 3:
        return None
    x, y = vals[lo - w0:hi - w0], other[lo - u0:hi - u0]
    both = np.isfinite(x) & np.isfinite(y)
    if both.sum() < 3:
        return None
    return float(np.median(np.abs(x[both] - y[both])))


def _merge_line(a, b):
    """One line from two pieces of it (hits, window start, values,
    evidence): the union of their windows, ``a``'s values where it has them."""
    (ha, ua, va, ea), (hb, ub, vb, eb) = a, b
    lo, hi = min(ua, ub), max(ua + va.size, ub + vb.size)
    out = np.full(hi - lo, np.nan)
    ev = np.zeros(hi - lo, bool)
    out[ub - lo:ub - lo + vb.size] = vb
    ev[ub - lo:ub - lo + vb.size] = eb
    keep = np.isfinite(va)
    out[ua - lo:ua - lo + va.size][keep] = va[keep]
    ev[ua - lo:ua - lo + va.size][keep] = ea[keep]
    return (ha + hb, lo, out, ev)


def _select(line, acc, gate_m, W, delta_m):
    """Stage two's distance selector (Eq. 11) for one line against the
    stronger lines accepted (``acc``, changed in place): where the two are
    drawn together at a spacing that fits no number of lanes, the one with
    less evidence there (cross-sections near its own supports) gives way
    over that stretch, not everywhere: a line carried unseen (in the blind
    sector, before a lane change) yields to one painted there, and a
    stronger line seen elsewhere does not erase a weaker one where it alone
    is seen.  Returns the line (maybe cut) or None."""
    hits, w0, vals, ev = line
    q = 0
    while q < len(acc):
        _h, u0, other, oev = acc[q]
        sep = _overlap_sep(w0, vals, u0, other)
        if sep is None or sep <= gate_m:       # elsewhere, or the same line
            q += 1
            continue
        nn = max(round(sep / W), 1)
        if not (abs(sep - nn * W) > delta_m and sep < W * 4):
            q += 1
            continue
        lo, hi = max(w0, u0), min(w0 + vals.size, u0 + other.size)
        a = slice(lo - w0, hi - w0)
        b = slice(lo - u0, hi - u0)
        both = np.isfinite(vals[a]) & np.isfinite(other[b])
        if np.sum(ev[a] & both) > np.sum(oev[b] & both):
            other = other.copy()
            other[b][both] = np.nan                # the accepted one yields here
            acc[q] = (_h, u0, other, oev)
        else:
            vals = vals.copy()
            vals[a][both] = np.nan
            if np.isfinite(vals).sum() < 2:
                return None
        q += 1
    return (hits, w0, vals, ev)


@njit(cache=True)
def _consistent_counts(s, o, win_m, tol_m):
    """Per hit of one track (chainage ``s`` ascending, road-frame offset
    ``o``): how many of its hits within +-win_m of chainage lie within
    tol_m of it across the road (itself included)."""
    n = s.size
    out = np.ones(n, np.int64)
    for i in range(n):
        j = i + 1
        while j < n and s[j] - s[i] <= win_m:
            if abs(o[j] - o[i]) <= tol_m:
                out[i] += 1
                out[j] += 1
            j += 1
    return out


def _line_pieces(hk, c_scan, c_v, d, s, seen_m, win_m, frac, tol_m, min_n, die_m):
    """The hits ``hk`` of one track's life that belong to a line, in pieces.

    A track also lives on hits that are not a line: a seam, a patch edge
    now and then within the gate.  Their offsets across the road scatter
    over the gate; a line's, faded or dashed, agree to a centimetre or two.
    A hit is a line's core hit when at least ``min_n`` hits of the track,
    and at least ``frac`` of the cross-sections, within +-win_m of chainage
    (itself included) lie within ``tol_m`` of it across the road (road
    frame: ``v + d`` with the tracker's ``d``).  A piece runs from a core
    hit to a core hit, with every hit of the track between them;
    consecutive core hits further apart than ``die_m`` of chainage in view
    (``seen_m``: cumulative chainage over which the track was in view)
    start a new piece.
    """
    if hk.size == 0:
        return []
    x = c_scan[hk]
    sh = s[x]
    n_c = _consistent_counts(sh, c_v[hk] + d[x], win_m, tol_m)
    n_x = np.searchsorted(s, sh + win_m, side="right") - np.searchsorted(s, sh - win_m, side="left")
    core = np.flatnonzero((n_c >= min_n) & (n_c >= frac * n_x))
    if core.size == 0:
        return []
    cut = np.flatnonzero(np.diff(seen_m[x[core]]) > die_m)
    starts = core[np.r_[0, cut + 1]]
    ends = core[np.r_[cut, core.size - 1]]
    return [hk[i:j + 1] for i, j in zip(starts, ends, strict=True)]


def _bundle(segs, c_scan, c_v, sc_sh, d0, *, knot_m: float = 1.0, sigma_v_m: float = 0.02,
            sigma_acc: float = 0.01, iters: int = 6):
    """Vehicle lateral offset d per cross-section from all line hits.

    Every hit of segment ``j`` at cross-section ``i`` says
    ``v = c_j - d(s_i)``: one line offset ``c_j`` across the road per segment
    of a track, one lateral offset ``d`` of the vehicle per metre of
    chainage (knots ``knot_m`` apart, linear between them).  Solved jointly
    by least squares with a smoothness prior on ``d`` (its second
    derivative along the road, ``sigma_acc`` per metre squared: a lane
    change takes tens of metres) and a weak pull towards the tracker's
    ``d0`` (it only fixes the common constant of ``c`` and ``d``, which
    the lines cannot).  The whole drive is one system: two lines seen
    together during a lane change tie the road frame before it to the one
    after it, however long the vehicle then drives with one line in view
    (a local estimate would let ``d`` drift there, and a line hidden under
    the vehicle would come back displaced).  Reweighted (Huber, then Tukey)
    so that a wrong association does not pull it.

    The system is eliminated onto the segments' offsets: ``d`` given ``c``
    is a banded solve; the Schur complement on ``c`` is one dense
    (segments x segments) matrix.
    """
    from scipy.linalg import cho_solve_banded, cholesky_banded
    from scipy.sparse import csc_matrix

    if not segs:
        return d0
    hk = np.concatenate([h for *_, h in segs])
    gid = np.concatenate([np.full(h.size, k) for k, (*_, h) in enumerate(segs)])
    J = len(segs)
    xi = c_scan[hk]
    v = c_v[hk].astype(float)
    s = np.maximum.accumulate(np.asarray(sc_sh, float))
    n_k = int(np.floor((s[-1] - s[0]) / knot_m)) + 2
    u = (s - s[0]) / knot_m
    kx = np.minimum(np.floor(u).astype(np.int64), n_k - 2)
    wx = u - kx
    kh, wh = kx[xi], wx[xi]
    s_knot = s[0] + knot_m * np.arange(n_k)
    d0k = np.interp(s_knot, s, d0)
    # the prior's banded part: second differences, and the pull to d0
    lam = 1.0 / (sigma_acc * knot_m ** 2) ** 2
    eps = 1.0 / 10.0 ** 2
    prior = np.zeros((3, n_k))
    if n_k >= 3:
        r = np.arange(1, n_k - 1)
        for a, ca in ((-1, 1.0), (0, -2.0), (1, 1.0)):
            for b, cb in ((-1, 1.0), (0, -2.0), (1, 1.0)):
                if a - b in (0, 1, 2):
                    np.add.at(prior[a - b], r + b, lam * ca * cb)
    prior[0] += eps
    ww = np.full(v.size, 1.0 / sigma_v_m ** 2)
    c_pri = np.asarray(group_median(v + d0[xi], gid)[1])   # a weak prior on each line's offset
    for it in range(iters):
        ab = prior.copy()
        ab[0] += np.bincount(kh, ww * (1 - wh) ** 2, n_k) + np.bincount(kh + 1, ww * wh ** 2, n_k)
        ab[1] += np.bincount(kh, ww * wh * (1 - wh), n_k)
        rhs = eps * d0k - np.bincount(kh, ww * (1 - wh) * v, n_k) - np.bincount(kh + 1, ww * wh * v, n_k)
        B = csc_matrix((np.r_[ww * (1 - wh), ww * wh], (np.r_[kh, kh + 1], np.r_[gid, gid])),
                       shape=(n_k, J))
        C = np.bincount(gid, ww, J) + eps
        b_c = np.bincount(gid, ww * v, J) + eps * c_pri
        fac = cholesky_banded(ab, lower=True)
        S = np.diag(C)
        for j0 in range(0, J, 64):
            Bj = B[:, j0:j0 + 64].toarray()
            S[:, j0:j0 + 64] -= B.T @ cho_solve_banded((fac, True), Bj)
        y = cho_solve_banded((fac, True), rhs)
        c = np.linalg.solve(S, b_c + B.T @ y)
        dk = cho_solve_banded((fac, True), rhs + B @ c)
        d_h = (1 - wh) * dk[kh] + wh * dk[kh + 1]
        res = v - c[gid] + d_h
        scale = max(1.4826 * float(np.median(np.abs(res))), 0.25 * sigma_v_m)
        a = np.abs(res) / scale
        if it < iters // 2:               # Huber (convex): a good start
            rw = np.minimum(1.0, 1.5 / np.maximum(a, 1e-12))
        else:                             # Tukey: wrong associations drop out
            rw = np.clip(1.0 - (a / 4.685) ** 2, 0.0, None) ** 2
        ww = rw / sigma_v_m ** 2
    return (1 - wx) * dk[kx] + wx * dk[kx + 1]


def _smooth_edges(x, k: int = 25):
    """Running median of a road edge over neighbouring cross-sections."""
    return rolling_median(x, k)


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


@njit(cache=True)
def _facts_kernel(B, src, n_f, w_f, match_m):
    """Per cross-section, the boundaries the road facts give (see
    :func:`apply_road_facts`): (bounds (n, K), source (n, K), ok (n,))."""
    n, L = B.shape
    K = int(np.max(n_f)) + 1 if n > 0 else 1
    out = np.full((n, K), np.nan)
    osrc = np.zeros((n, K), np.int8)
    ok = np.zeros(n, np.bool_)
    for r in range(n):
        nl = n_f[r]
        if nl <= 0:
            continue
        W = w_f[r]
        best = -1e18
        ba = 0.0
        for i in range(L):                       # anchor: boundary i is grid position j
            bi = B[r, i]
            if bi != bi:
                continue
            for j in range(nl + 1):
                a = bi + j * W                   # grid: a - m W, m = 0..nl
                if not (a > 0.0 and a - nl * W < 0.0):
                    continue                     # the vehicle drives on the road
                score = 0.0
                for k in range(L):
                    bk = B[r, k]
                    if bk != bk:
                        continue
                    m = round((a - bk) / W)
                    e = abs(a - m * W - bk)
                    if m < 0 or m > nl or e > match_m:
                        continue
                    score += (10.0 if src[r, k] == 1 else 1.0) - e
                if score > best:
                    best = score
                    ba = a
        if best <= -1e17:
            continue
        ok[r] = True
        for m in range(nl + 1):
            g = ba - m * W
            out[r, m] = g
            osrc[r, m] = 4
            eb = match_m
            for k in range(L):                   # a boundary seen there keeps its place
                bk = B[r, k]
                if bk == bk and abs(bk - g) <= eb:
                    eb = abs(bk - g)
                    out[r, m] = bk
                    osrc[r, m] = src[r, k]
    return out, osrc, ok


def apply_road_facts(lm: LaneModel, s, facts, *, match_m: float = 0.3, delta_m: float = 0.6,
                     min_len_m: float = 20.0, unseen: tuple = ()) -> list[dict]:
    """Make the lane model obey what the survey crew wrote down.

    ``facts``: :class:`arcs.session.RoadFact` (``[[road]]``), sorted by
    ``from_chainage_m``; ``s``: the contract chainage of every cross-section.
    Where a fact holds, the boundaries are ``lanes + 1`` places
    ``lane_width_m`` apart that include the vehicle's own place (it drives
    on the road), placed on the boundaries seen (painted lines first, each
    within ``match_m`` of its place; a boundary seen keeps its own place,
    the others are ``road_facts``).  The facts win; where the data
    contradict them (another lane count: fewer only where both sides of the
    road are seen (``unseen``), a lane width more than ``delta_m``
    off between two painted lines, a painted line between two places) over
    more than ``min_len_m`` of chainage, the fact's report says so.

    Returns one report per fact: ``from_chainage_m``, ``lanes``,
    ``lane_width_m``, ``applied_m`` (chainage where it set the lanes),
    ``contradicted_m`` and, when contradicted, ``warning``.
    """
    s = np.asarray(s, float)
    n = s.size
    if not facts or n == 0:
        return []
    starts = np.array([f.from_chainage_m for f in facts])
    k = np.searchsorted(starts, s, side="right") - 1
    has = k >= 0
    n_f = np.where(has, np.array([f.lanes for f in facts])[np.maximum(k, 0)], 0).astype(np.int64)
    w_f = np.where(has, np.array([f.lane_width_m for f in facts])[np.maximum(k, 0)], 0.0)
    B, src = lm.bounds, lm.source
    nb = np.sum(np.isfinite(B), axis=1)
    n_model = np.maximum(nb - 1, 0)
    # contradictions of the data (before the facts are applied)
    is_line = src == SRC_LINE
    with np.errstate(invalid="ignore"):
        gaps = B[:, :-1] - B[:, 1:]
        both = is_line[:, :-1] & is_line[:, 1:]
        wmax = np.where(w_f > 0, w_f, 1.0)[:, None]
        m_g = np.round(gaps / wmax)
        bad_w = both & np.isfinite(gaps) & ((m_g < 1) | (np.abs(gaps - m_g * wmax) > delta_m * np.maximum(m_g, 1)))
    # fewer lanes than the facts are no contradiction where a side of the
    # road is never seen (the mounting): the lanes there could not be
    contra_count = has & (n_model > 0) & ((n_model > n_f) | ((n_model < n_f) & (not unseen)))
    contra_width = has & bad_w.any(axis=1)
    G, gsrc, ok = _facts_kernel(np.ascontiguousarray(B), np.ascontiguousarray(src), n_f, w_f, match_m)
    # painted lines the facts have no place for (within the road's span)
    unexplained = np.zeros(n, bool)
    if G.shape[1]:
        with np.errstate(invalid="ignore"):
            d = np.abs(B[:, :, None] - G[:, None, :])
            near = np.min(np.where(np.isfinite(d), d, np.inf), axis=2) <= match_m
            inside = (B < _nanmax_rows(G)[:, None] - match_m) & (B > -_nanmax_rows(-G)[:, None] + match_m)
        unexplained = ok & np.any(is_line & inside & ~near, axis=1)
    ds = np.r_[0.0, np.abs(np.diff(s))]
    lm.facts_contradicted = contra_count | contra_width | unexplained     # per cross-section
    reports = []
    for j, f in enumerate(facts):
        m = has & (k == j)
        rep = dict(from_chainage_m=f.from_chainage_m, lanes=f.lanes, lane_width_m=f.lane_width_m,
                   applied_m=round(float(ds[m & ok].sum()), 1))
        parts = []
        for name, c in (("lanes", contra_count), ("width", contra_width), ("line", unexplained)):
            L = float(ds[m & c].sum())
            if L > min_len_m:
                parts.append((name, L))
        rep["contradicted_m"] = round(float(ds[m & (contra_count | contra_width | unexplained)].sum()), 1)
        if parts:
            seen = np.bincount(n_model[m & contra_count]).argmax() if (m & contra_count).any() else f.lanes
            words = {"lanes": f"{int(seen)} lanes seen", "width": "painted lines at another lane width",
                     "line": "a painted line between the lanes given"}
            rep["warning"] = (f"road facts from {f.from_chainage_m:g} m ({f.lanes} lanes of "
                              f"{f.lane_width_m:g} m) contradicted by the data: "
                              + ", ".join(f"{words[p]} over {L:.0f} m" for p, L in parts)
                              + "; the facts are used")
        if not (m & ok).any() and m.any():
            rep["warning"] = (f"road facts from {f.from_chainage_m:g} m: no boundary seen to place "
                              f"them on; the lanes seen are used")
        reports.append(rep)
    if ok.any():
        K = max(G.shape[1], B.shape[1])
        nb2 = np.full((n, K), np.nan)
        ns2 = np.zeros((n, K), np.int8)
        nb2[:, :B.shape[1]] = B
        ns2[:, :B.shape[1]] = src
        nb2[ok] = np.nan
        ns2[ok] = SRC_NONE
        nb2[ok, :G.shape[1]] = G[ok]
        ns2[ok, :G.shape[1]] = gsrc[ok]
        lm.bounds, lm.source = nb2, ns2
        lm._table = None
    return reports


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
