"""Whether the number of lanes under a structure is fixed by the data.

A lane table is only as good as its lane count: two lanes reported under a
four-lane barrier give a permit office two clearances over the wrong parts
of the road, each of them plausible.  The lane model's count is fixed where
both outermost boundaries are ended by something seen (a painted line, the
scanned road's edge, a wall beside the road) and the lanes between them are
about a lane wide; it is not where the road goes on beyond a boundary that
was only placed at the lane width, where a side of the road is never seen,
where a lane is as wide as two, where the count rests on separators
never seen (more of them in a row than the blind sector under the vehicle
hides, or splitting the space between two seen boundaries into lanes wider
than the painted ones), or where the count changes under the structure.  :func:`lane_count_doubt` says which of these hold (one plain
sentence each), or None.

Entry point: :func:`lane_count_doubt` (the structure's ``lane_count_doubt``).
"""

from __future__ import annotations

import warnings

import numpy as np

from arcs.pipeline.lane_model import SRC_EDGE, SRC_FACTS, SRC_LINE, SRC_WALL, SRC_WIDTH

__all__ = ["lane_count_doubt", "side_facts", "unseen_separators"]

# an outermost painted line seen on less of its length than this (the share
# of the cross-sections in view holding it) is broken: dashed or faded
BROKEN_LINE = 0.5

# boundaries something was seen at (a painted line, the road's edge, a wall)
_SEEN = (SRC_LINE, SRC_EDGE, SRC_WALL)


def _median(x) -> float:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.median(x)) if x.size else float("nan")


def _mode(x) -> int:
    x = np.asarray(x, np.int64)
    if x.size == 0:
        return 0
    vals, cnt = np.unique(x, return_counts=True)
    return int(vals[np.argmax(cnt)])


def side_facts(lm, road_left, road_right, rows) -> dict:
    """What ends the road at either side over the cross-sections ``rows``:
    per side (``left`` / ``right``) the outermost boundary's source (the
    most frequent), the metres of road seen beyond it (median; up to the
    wall beside the road where one stands there), whether a wall stands
    there and (``support``) the share of its length a painted line there
    was seen on (median; NaN where it is no painted line); with ``n_lanes`` (the most frequent count), ``counts`` (the
    counts seen and their fractions) and ``widths`` (median width per lane)."""
    B = np.asarray(lm.bounds, float)[rows]
    src = np.asarray(lm.source)[rows]
    nb = np.sum(np.isfinite(B), axis=1)
    ok = nb >= 2
    out = dict(n_lanes=0, counts={}, widths=[], between_lines=[], left={}, right={})
    if not ok.any():
        return out
    B, src, nb = B[ok], src[ok], nb[ok]
    rl = np.asarray(road_left, float)[rows][ok]
    rr = np.asarray(road_right, float)[rows][ok]
    i = np.arange(B.shape[0])
    last = nb - 1
    n_l = nb - 1
    vals, cnt = np.unique(n_l, return_counts=True)
    out["counts"] = {int(v): float(c) / n_l.size for v, c in zip(vals, cnt, strict=True)}
    nl = int(vals[np.argmax(cnt)])
    out["n_lanes"] = nl
    same = n_l == nl
    out["widths"] = [_median(B[same, k] - B[same, k + 1]) for k in range(nl)]
    out["between_lines"] = [bool(np.mean((src[same, k] == SRC_LINE) & (src[same, k + 1] == SRC_LINE)) >= 0.5)
                            for k in range(nl)]
    for side, b, s, road, wall in (
            ("left", B[:, 0], src[:, 0], rl, _walls(lm, "left", rows, ok)),
            ("right", B[i, last], src[i, last], rr, _walls(lm, "right", rows, ok))):
        sign = 1.0 if side == "left" else -1.0
        walled = np.isfinite(wall)
        end = np.where(walled, sign * np.fmin(sign * road, sign * wall), road)
        with np.errstate(invalid="ignore"):
            beyond = np.maximum(sign * (end - b), 0.0)
        out[side] = dict(source=_mode(s), beyond_m=_median(beyond),
                         support=_median(_line_support(lm, rows, ok, b, s)),
                         wall=bool(np.mean(walled) >= 0.5),
                         wall_m=_median(sign * (wall - b)) if walled.any() else None)
    return out


def unseen_separators(lm, rows) -> dict:
    """The separators placed at the lane width (never seen) between two
    seen boundaries (painted line, road edge, wall) over cross-sections
    ``rows``: ``run`` per cross-section the most of them in a row (0 where
    none); ``excess`` per cross-section how much wider (m) the lanes they
    split a space into are than the median lane between two painted lines
    of the same cross-section (0 where none, or no such lane); ``lanes``
    per cross-section the 1-based first and last lane of the widest run."""
    B = np.asarray(lm.bounds, float)[rows]
    S = np.asarray(lm.source)[rows]
    n, m = B.shape if B.ndim == 2 else (0, 0)
    out = dict(run=np.zeros(n, int), excess=np.zeros(n), lanes=np.zeros((n, 2), int))
    if n == 0 or m < 3:
        return out
    fin = np.isfinite(B)
    seen = fin & np.isin(S, _SEEN)
    hid = fin & (S == SRC_WIDTH)
    col = np.arange(m)
    # per column the previous and the next seen boundary (-1 / m where none)
    prev = np.maximum.accumulate(np.where(seen, col, -1), axis=1)
    nxt = np.minimum.accumulate(np.where(seen, col, m)[:, ::-1], axis=1)[:, ::-1]
    i = np.arange(n)[:, None]
    inside = hid & (prev >= 0) & (nxt < m)
    # every boundary between the two seen ones is placed at the lane width
    nh = np.cumsum(hid, axis=1)
    pc, qc = np.clip(prev, 0, m - 1), np.clip(nxt, 0, m - 1)
    run = np.where(inside, qc - pc - 1, 0)
    inside &= (nh[i, qc] - nh[i, pc]) == run
    run = np.where(inside, run, 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        gap = np.where(inside, (B[i, pc] - B[i, qc]) / np.maximum(qc - pc, 1), np.nan)
        lane_w = B[:, :-1] - B[:, 1:]
        painted = (S[:, :-1] == SRC_LINE) & (S[:, 1:] == SRC_LINE) & fin[:, :-1] & fin[:, 1:]
        pw = np.where(painted, lane_w, np.nan)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            wp = np.nanmedian(pw, axis=1) if pw.shape[1] else np.full(n, np.nan)
        ex = np.nanmax(np.where(np.isfinite(gap), gap - wp[:, None], -np.inf), axis=1)
    out["run"] = run.max(axis=1)
    out["excess"] = np.where(np.isfinite(ex), np.maximum(ex, 0.0), 0.0)
    j = np.argmax(run, axis=1)
    out["lanes"] = np.c_[pc[np.arange(n), j] + 1, qc[np.arange(n), j]]
    return out


def _line_support(lm, rows, ok, b, src):
    """Per cross-section the share of the painted line at ``b`` seen near
    it (``lm.line_support``; NaN where ``b`` is no painted line or the
    model has no shares)."""
    sup = getattr(lm, "line_support", None)
    if sup is None:
        return np.full(b.shape, np.nan)
    M = np.asarray(lm.lines, float)[rows][ok]
    L = np.asarray(sup, float)[rows][ok]
    with np.errstate(invalid="ignore"):
        d = np.abs(M - b[:, None])
    d = np.where(np.isfinite(d), d, np.inf)
    j = np.argmin(d, axis=1)
    i = np.arange(b.size)
    return np.where((d[i, j] < 1e-6) & (src == SRC_LINE), L[i, j], np.nan)


def _walls(lm, side, rows, ok):
    """Per cross-section the innermost thing beside the road on ``side``
    (the nearer of the persistent and the local one; NaN where none)."""
    a = getattr(lm, f"near_{side}", None)
    b = getattr(lm, f"obst_{side}", None)
    n = np.asarray(lm.sh).size
    a = np.full(n, np.nan) if a is None else np.asarray(a, float)
    b = np.full(n, np.nan) if b is None else np.asarray(b, float)
    a, b = a[rows][ok], b[rows][ok]
    if side == "left":
        return np.fmin(a, b)
    return np.fmax(a, b)


def lane_count_doubt(lm, road_left, road_right, rows, o, unseen=(), facts: bool = False
                     ) -> list[str] | None:
    """Why the number of lanes over cross-sections ``rows`` (a structure's)
    is not fixed by the data, one plain sentence per reason; None when it
    is.

    ``road_left`` / ``road_right``: per cross-section the lateral extent of
    the road the profile scanner saw (m, path frame, left +); ``o``: the
    clearance options (``lane_width_m``, ``min_lane_m``); ``unseen``: the
    sides the scanner's mounting never sees; ``facts``: the session's road facts set the lanes (their own doubt is
    ``road_facts_doubt``).

    Reasons: more road than a lane needs (``min_lane_m``) seen beyond an
    outermost painted line seen on less than half of its length
    (``BROKEN_LINE``): an edge line is drawn solid, a separator dashed, so
    a broken outermost line is as likely a separator with a lane beyond it
    whose edge line is faded (random seeds 36409, 88161, 95256); the road seen beyond an outermost boundary that no painted
    line, road edge or wall fixes (a boundary at the lane width) is wider
    than ``min_lane_m`` (room for a lane); a side of the road never seen; a
    lane wider than two lanes (``2 lane_width_m + lane_delta_m``) between
    two painted lines, or than one and a half lanes where it is not
    between two, or narrower than ``min_lane_m``; the lane count changing
    over more than a tenth of the structure.  A lane up to two lanes wide
    between two painted lines is one lane without a separator as often as
    two (both simulators, and the roads they model, draw such a road as
    one lane); its clearance is the lowest over all of it, so no lane of
    the road lies outside it.
    """
    rows = np.asarray(rows)
    if rows.dtype == bool:
        rows = np.flatnonzero(rows)
    if rows.size == 0:
        return None
    f = side_facts(lm, road_left, road_right, rows)
    nl = f["n_lanes"]
    if nl == 0:
        return ["no lane boundaries under the structure"]
    W = float(o["lane_width_m"])
    room = float(o["min_lane_m"])          # road enough for a lane (the lane model's own)
    dW = float(o["lane_delta_m"])
    why = []
    if facts:
        # the road facts set the lanes; where the data contradict them the
        # structure's road_facts_doubt says so
        return None
    for side in ("left", "right"):
        sf = f[side]
        edge = "lane 1" if side == "left" else f"lane {nl}"
        if side in unseen:
            why.append(f"the {side} side of the road is never seen by the profile scanner: lanes "
                       f"{side} of {edge} are not surveyed")
            continue
        src = sf["source"]
        beyond = sf["beyond_m"]
        sup = sf.get("support", float("nan"))
        if src == SRC_LINE and np.isfinite(beyond) and beyond > room and sup < BROKEN_LINE:
            why.append(f"{beyond:.1f} m of road {side} of {edge} lies in no lane, beyond a painted line "
                       f"seen on {100 * sup:.0f} % of its length: a lane separator's dashes as much as "
                       "an edge line, the road beyond it may hold a lane")
            continue
        if src in (SRC_LINE, SRC_WALL, SRC_FACTS):
            continue
        if src == SRC_WIDTH and np.isfinite(beyond) and beyond > room:
            why.append(f"{beyond:.1f} m of road {side} of {edge} lies in no lane: no painted line, "
                       f"road edge or wall ends {edge} there (its {side} boundary is placed at the "
                       "lane width)")
    for k, (w, lines) in enumerate(zip(f["widths"], f["between_lines"], strict=True), start=1):
        if not np.isfinite(w):
            continue
        if lines and w > 2 * W + dW:
            why.append(f"lane {k} is {w:.1f} m wide between two painted lines: more than two lanes "
                       "under one")
        elif not lines and w > 1.5 * W:
            why.append(f"lane {k} is {w:.1f} m wide and not between two painted lines: it may hold "
                       "two lanes, or a lane and the road beside it")
        elif w < float(o["min_lane_m"]):
            why.append(f"lane {k} is {w:.1f} m wide: narrower than a lane")
    why += _unseen_separator_doubts(lm, rows, dW)
    other = {k: v for k, v in f["counts"].items() if k != nl}
    if other and sum(other.values()) > 0.1:
        seen = ", ".join(str(k) for k in sorted(f["counts"]))
        why.append(f"the lane count changes under the structure ({seen} lanes)")
    return why or None


def _unseen_separator_doubts(lm, rows, dW) -> list[str]:
    """The lane count's doubts from separators never seen (see
    :func:`lane_count_doubt`)."""
    u = unseen_separators(lm, rows)
    why = []
    if u["run"].size == 0:
        return why
    many = u["run"] >= 2
    if np.mean(many) >= 0.5:
        k = int(np.median(u["run"][many]))
        a, b = (int(v) for v in np.median(u["lanes"][many], axis=0))
        why.append(f"lanes {a}-{b} are split by {k} separators in a row that were never seen "
                   "(placed at the lane width): the blind sector under the vehicle hides one line, "
                   "not several; the road there may hold another number of lanes")
    ex = float(np.median(u["excess"]))
    if ex > dW:
        one = (u["run"] >= 1) & (u["excess"] > dW)
        a, b = (int(v) for v in np.median(u["lanes"][one], axis=0)) if one.any() else (0, 0)
        why.append(f"lanes {a}-{b}, split by separators never seen (placed at the lane width), are "
                   f"{ex:.2f} m wider than the lanes between painted lines: the space between the "
                   "lines beside them may hold road beyond an unseen edge line, or one of those "
                   "lines is none")
    return why
