"""Lane lines tracked along the drive, and the lane model built from them.

Candidates (:mod:`arcs.pipeline.painted_lines`) are tracked in the road's
frame: every line has a fixed offset across the road and the vehicle's
lateral offset relative to the road is the common mode of the lines seen in
a scan.  Lines persist while unseen in the blind sector and through the
gaps of dashed separators; a line the scanner should see but does not for
``die_m`` ends; lines never seen are never invented.  The road frame comes
from the whole drive at once (:mod:`arcs.pipeline.road_frame`), a boundary never seen is
inferred from the lane width (Eq. 11) and flagged.

Entry point: :func:`track_lines` (returns a
:class:`arcs.pipeline.lane_model.LaneModel`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from arcs.pipeline.lane_model import (
    SRC_EDGE,
    SRC_LINE,
    SRC_NONE,
    SRC_WIDTH,
    LaneModel,
    _nanmax_rows,
    rolling_median,
)
from arcs.pipeline.road_frame import _bundle

__all__ = ["track_lines"]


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
def _back_start(sc_s, vis, a, die_m, lo=0, i0=-1, seen_vis=0.0):
    """Earliest cross-section a line first hit at ``a`` persists back to:
    walking back, invisible stretches confirm it, a visible stretch longer
    than ``die_m`` without a hit ends it.

    ``vis`` may be a block of the drive's cross-sections starting at ``lo``
    (the walk then covers ``a - 1`` down to ``lo``), continued from an
    earlier block's ``(i0, seen_vis)``: returns (i0, seen_vis, ended)."""
    if i0 < 0:
        i0 = a
    for i in range(a - 1, lo - 1, -1):
        if vis[i - lo]:
            seen_vis += sc_s[i + 1] - sc_s[i]
            if seen_vis > die_m:
                return i0, seen_vis, True
        else:
            seen_vis = 0.0
            i0 = i
    return i0, seen_vis, False


def _drawn_window(sc_sh, s_mono, s_hit, oc, d, vlo, vhi, blind_lo, blind_hi, a, b, lo_s, hi_s,
                  ext_m, die_m, block=4096):
    """A segment's line drawn over the drive: (w0, vp) with ``vp`` its
    path-frame offset over the cross-sections ``w0 .. w0 + vp.size`` it is
    drawn on or near (``lo_s .. hi_s`` of chainage, widened back to where it
    persists before its first hit, :func:`_back_start`), and
    ``vis``-tested blocks computed only as far back as that walk goes.

    The road-fixed offset between the hits is ``np.interp`` of the hits'
    running median; with the hits' chainages strictly increasing every
    element of it depends only on its own chainage, so a window of it is
    the whole drive's over that window (otherwise it is computed over the
    whole drive, as np.interp then depends on the search order)."""
    if s_hit.size > 1 and not np.all(s_hit[1:] > s_hit[:-1]):
        full = np.interp(sc_sh, s_hit, oc) - d

        def vp_of(i, j):
            return full[i:j]
    else:
        def vp_of(i, j):
            return np.interp(sc_sh[i:j], s_hit, oc) - d[i:j]

    hi, i0, seen = a, -1, 0.0
    while hi > 0:
        lo = max(0, hi - block)
        vp = vp_of(lo, hi)
        vis = (vp >= vlo[lo:hi]) & (vp <= vhi[lo:hi]) & ~((vp > blind_lo[lo:hi]) & (vp < blind_hi[lo:hi]))
        i0, seen, ended = _back_start(sc_sh, vis, hi, die_m, lo, i0 if i0 >= 0 else a, seen)
        if ended:
            break
        hi = lo
        block *= 2
    if i0 < 0:
        i0 = a
    if i0 < a:
        lo_s = min(lo_s, sc_sh[i0] - ext_m)
    w0 = min(i0, a, int(np.searchsorted(s_mono, lo_s, side="left")))
    w1 = max(b, int(np.searchsorted(s_mono, hi_s, side="right")))
    return w0, lo_s, vp_of(w0, w1)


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
        # before its first hit the line persists backwards too, while the
        # scanner could not have seen it (same rule as forwards); it is
        # drawn ext_m beyond its first and last hits even where the tracker's
        # life of it ends sooner (a line lost and started again by another
        # track, which extends it in stage two, leaves no gap between them).
        # Only over that window of the drive (a survey hour has hundreds of
        # segments and ~10^5 cross-sections)
        w0, lo_s, vp = _drawn_window(sc_sh, s_mono, s_hit, oc, d, vlo, vhi, blind_lo, blind_hi, a, b,
                                     lo_s, hi_s, ext_m, die_m)
        w1 = w0 + vp.size
        vals = np.where((sc_sh[w0:w1] >= lo_s) & (sc_sh[w0:w1] <= hi_s), vp, np.nan)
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
    M = _lines_per_row(n, [(w0, vals) for _, w0, vals, _ev in acc])
    # per line and cross-section the share of the cross-sections in view
    # within +-15 m of chainage holding a candidate on it (a solid line
    # near 1, a dashed separator its dash share): beside M
    Lsup = _lines_per_row(n, [(w0, vals) for _, w0, vals, _ev in acc],
                          extra=[_support_share(w0, vals, c_scan, c_v, s_mono, vlo, vhi, blind_lo,
                                                blind_hi) for _, w0, vals, _ev in acc])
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
    lm.line_support = Lsup[:, :wm].copy()
    lm.source = src
    lm.d = dhist
    return lm


def _support_share(w0, vals, c_scan, c_v, s_mono, vlo, vhi, blo, bhi, *, tol_m: float = 0.08,
                   win_m: float = 15.0):
    """Per cross-section of a drawn line (window from ``w0``, offsets
    ``vals``) the share of its cross-sections in view within +-``win_m``
    of chainage that hold a candidate within ``tol_m`` of it (NaN where
    none is in view)."""
    n = vals.size
    ka, kb = np.searchsorted(c_scan, [w0, w0 + n])
    cx = c_scan[ka:kb] - w0
    with np.errstate(invalid="ignore"):
        on = np.abs(c_v[ka:kb] - vals[cx]) <= tol_m
    hit = np.zeros(n, bool)
    hit[cx[on]] = True
    x = slice(w0, w0 + n)
    with np.errstate(invalid="ignore"):
        view = (np.isfinite(vals) & (vals >= vlo[x] + 0.1) & (vals <= vhi[x] - 0.1)
                & ~((vals > blo[x] - 0.1) & (vals < bhi[x] + 0.1)))
    hit &= view
    s = s_mono[x]
    lo = np.searchsorted(s, s - win_m, side="left")
    hi = np.searchsorted(s, s + win_m, side="right")
    cv, ch = np.r_[0, np.cumsum(view)], np.r_[0, np.cumsum(hit)]
    nv = cv[hi] - cv[lo]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(nv > 0, (ch[hi] - ch[lo]) / np.maximum(nv, 1), np.nan)


def _lines_per_row(n, windows, extra=None):
    """(n, w) offsets of the lines at every cross-section, left (largest)
    first, NaN after: ``windows`` are (w0, vals) with NaN where a line is
    not drawn; ``w`` is the most lines at any cross-section (at least 1).
    With ``extra`` (one array per window, the window's shape) its values
    take the places of the lines' offsets.

    Gathered as (row, value) pairs, not one column per line over the whole
    drive (an hour accepts hundreds of line segments, a cross-section
    crosses a few): the rows hold what sorting that (n, lines) table
    would, its all-NaN columns left out."""
    if windows:
        rows = np.concatenate([w0 + np.flatnonzero(np.isfinite(v)) for w0, v in windows])
        vals = np.concatenate([v[np.isfinite(v)] for _, v in windows])
        xv = (np.concatenate([e[np.isfinite(v)] for (_, v), e in zip(windows, extra, strict=True)])
              if extra is not None else vals)
    else:
        rows, vals = np.zeros(0, np.int64), np.zeros(0)
        xv = vals
    o = np.lexsort((-vals, rows))          # by row, then largest first
    rows, xv = rows[o], xv[o]
    cnt = np.bincount(rows, minlength=n)
    rank = np.arange(rows.size) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    M = np.full((n, max(int(cnt.max(initial=0)), 1)), np.nan)
    M[rows, rank] = xv
    return M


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


def _smooth_edges(x, k: int = 25):
    """Running median of a road edge over neighbouring cross-sections."""
    return rolling_median(x, k)
