"""The road facts: what the survey crew wrote down about the road
(``[[road]]`` in the session: lane count and width from a chainage on),
applied to the lane model, and where the data contradict them.

Entry point: :func:`apply_road_facts`.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from arcs.pipeline.lane_model import SRC_LINE, SRC_NONE, LaneModel, _nanmax_rows

__all__ = ["apply_road_facts"]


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
