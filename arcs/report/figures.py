"""Report figures as inline SVG (vector: crisp on screen and in the PDF).

matplotlib is not a dependency; these are small purpose-made plots:

- :func:`cross_section_svg`: the cross-section at a lane's minimum, like the
  paper's Figure 10b (road, overhead, lane boundaries, the minimum marked);
- :func:`profile_svg`: clearance along the structure, one line per lane;
- :func:`plan_svg`: decimated plan view, straightened along the structure;
- :func:`viewer_payload`: the point data for the inline 3D viewer
  (``arcs/report/templates/viewer.js``);
- :func:`render_3d_png`: a pyvista off-screen render for print.

Point markers are written with vectorised string operations (numpy char
functions), not a Python loop per point.  Heights in the cross-section are
relative to the road surface at the minimum, so the clearance can be read
off the axis.
"""

from __future__ import annotations

import base64
import json
import logging
import math
from html import escape

import numpy as np

from arcs.report.units import Units

__all__ = ["CLASS_COLOURS", "cross_section_svg", "profile_svg", "plan_svg",
           "viewer_payload", "render_3d_png", "LANE_COLOURS"]

log = logging.getLogger(__name__)

# pipeline cls -> colour (0 other, 1 road, 2 overhead, 3 lane marking, 4 noise)
CLASS_COLOURS = ("#b8b8b8", "#7a7a7a", "#1f4e79", "#e69f00", "#d62728")
CLASS_NAMES = ("other", "road", "overhead", "lane marking", "noise")
LANE_COLOURS = ("#0072b2", "#009e73", "#cc79a7", "#d55e00", "#56b4e9", "#8c6d31")
MIN_COLOUR = "#d00000"


def _nice_step(span: float, target: int = 8) -> float:
    """A 1-2-5 tick step giving about ``target`` ticks over ``span``."""
    if not math.isfinite(span) or span <= 0:
        return 1.0
    raw = span / target
    mag = 10 ** math.floor(math.log10(raw))
    for m in (1, 2, 5, 10):
        if raw <= m * mag:
            return m * mag
    return 10 * mag


def _fmt_tick(v: float, step: float) -> str:
    d = max(0, -int(math.floor(math.log10(step) + 1e-9))) if step < 1 else 0
    return f"{v:.{d}f}"


class _Axes:
    """Linear map from data to an SVG viewport with margins."""

    def __init__(self, x0, x1, y0, y1, width, height, ml=52, mr=14, mt=26, mb=38, equal=False):
        if not x1 > x0:
            x0, x1 = x0 - 1, x1 + 1
        if not y1 > y0:
            y0, y1 = y0 - 1, y1 + 1
        self.W, self.H = width, height
        pw, ph = width - ml - mr, height - mt - mb
        sx, sy = pw / (x1 - x0), ph / (y1 - y0)
        if equal:
            s = min(sx, sy)
            # grow the data range of the looser axis so 1 m is the same both ways
            cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
            x0, x1 = cx - pw / s / 2, cx + pw / s / 2
            y0, y1 = cy - ph / s / 2, cy + ph / s / 2
            sx = sy = s
        self.x0, self.x1, self.y0, self.y1 = x0, x1, y0, y1
        self.sx, self.sy, self.ml, self.mt, self.pw, self.ph = sx, sy, ml, mt, pw, ph

    def X(self, x):
        return self.ml + (np.asarray(x, float) - self.x0) * self.sx

    def Y(self, y):
        return self.mt + self.ph - (np.asarray(y, float) - self.y0) * self.sy

    def frame(self, xlabel: str, ylabel: str, xstep=None, ystep=None, *, yscale: float = 1.0,
              yflip: bool = False) -> list[str]:
        """Box, grid, ticks and labels.  ``yscale`` maps plotted y to the
        value printed (exaggerated axes); ``yflip`` prints -y (offsets that
        grow downwards)."""
        out = []
        xs = xstep or _nice_step(self.x1 - self.x0)
        ys = ystep or _nice_step((self.y1 - self.y0) * yscale, 6)
        out.append(f'<rect x="{self.ml}" y="{self.mt}" width="{self.pw:.1f}" height="{self.ph:.1f}" '
                   'fill="#ffffff" stroke="#444" stroke-width="0.8"/>')
        for v in np.arange(math.ceil(self.x0 / xs) * xs, self.x1 + 1e-9, xs):
            px = float(self.X(v))
            out.append(f'<line x1="{px:.1f}" y1="{self.mt}" x2="{px:.1f}" y2="{self.mt + self.ph:.1f}" '
                       'stroke="#e3e3e3" stroke-width="0.6"/>')
            out.append(f'<text x="{px:.1f}" y="{self.mt + self.ph + 13:.1f}" class="tick" '
                       f'text-anchor="middle">{_fmt_tick(v, xs)}</text>')
        lo, hi = self.y0 * yscale, self.y1 * yscale
        for t in np.arange(math.ceil(lo / ys) * ys, hi + 1e-9, ys):
            py = float(self.Y(t / yscale))
            shown = -t if yflip else t
            out.append(f'<line x1="{self.ml}" y1="{py:.1f}" x2="{self.ml + self.pw:.1f}" y2="{py:.1f}" '
                       'stroke="#e3e3e3" stroke-width="0.6"/>')
            out.append(f'<text x="{self.ml - 5}" y="{py + 3.5:.1f}" class="tick" '
                       f'text-anchor="end">{_fmt_tick(shown + 0.0, ys)}</text>')
        out.append(f'<text x="{self.ml + self.pw / 2:.1f}" y="{self.H - 6}" class="lab" '
                   f'text-anchor="middle">{escape(xlabel)}</text>')
        out.append(f'<text transform="translate(12 {self.mt + self.ph / 2:.1f}) rotate(-90)" class="lab" '
                   f'text-anchor="middle">{escape(ylabel)}</text>')
        return out

    def clip(self, cid: str) -> str:
        return (f'<clipPath id="{cid}"><rect x="{self.ml}" y="{self.mt}" width="{self.pw:.1f}" '
                f'height="{self.ph:.1f}"/></clipPath>')


# A layer of more markers than this is drawn on a grid of cells one marker
# wide (see _dots_path): the PDF's layout engine parses every path command
# in Python, so a figure's cost follows its marker count.
DOTS_EXACT_MAX = 1500


def _dots_path(px, py, size: float, colour: str, clip: str = "", *,
               exact_max: int = DOTS_EXACT_MAX, stats: list | None = None) -> str:
    """One <path> of small squares (side ``size`` px) centred on (px, py),
    built vectorised.

    Each square is a stroked segment ``M x y h size`` (stroke width
    ``size``, butt caps: the same square as a filled one, with 3 numbers
    instead of 5).  A layer of more than ``exact_max`` points is drawn as
    the cells of a grid ``size`` px wide (aligned on the SVG origin) that
    hold at least one of its points, runs of adjacent cells as one segment
    along whichever axis gives fewer: no point is left out, and each is
    drawn at most one marker width (``size`` px) from its exact place
    (its own square and its cell's overlap).  ``stats``: gets ``(points,
    segments)`` appended.
    """
    px, py = np.asarray(px, float), np.asarray(py, float)
    ok = np.isfinite(px) & np.isfinite(py)
    if not ok.any():
        return ""
    px, py = px[ok], py[ok]
    h = size / 2
    if px.size <= exact_max:
        xs = np.char.mod("%.1f", px - h)
        ys = np.char.mod("%.1f", py)
        seg = np.char.add(np.char.add(np.char.add("M", xs), " "), ys)
        d = f"h{size:g}".join(seg.tolist()) + f"h{size:g}"
        n_seg = px.size
    else:
        d, n_seg = _cell_runs(px, py, size)
    if stats is not None:
        stats.append((int(px.size), int(n_seg)))
    cp = f' clip-path="url(#{clip})"' if clip else ""
    return f'<path d="{d}" fill="none" stroke="{colour}" stroke-width="{size:g}"{cp}/>'


def _cell_runs(px, py, size: float) -> tuple[str, int]:
    """Path data of the occupied cells (``size`` px grid) of points (px, py)
    as runs of adjacent cells (stroked segments ``size`` wide), along x or
    along y, whichever needs fewer; and the number of runs."""
    ij = np.unique(np.column_stack([np.floor(px / size), np.floor(py / size)]).astype(np.int64), axis=0)
    best = None
    for axis in (0, 1):                       # runs along x (rows), or along y (columns)
        a, b = ij[:, axis], ij[:, 1 - axis]
        o = np.lexsort((a, b))
        a, b = a[o], b[o]
        start = np.ones(a.size, bool)
        start[1:] = (b[1:] != b[:-1]) | (a[1:] != a[:-1] + 1)
        first = np.flatnonzero(start)
        length = np.diff(np.append(first, a.size))
        if best is None or first.size < best[0].size:
            best = (a[first], b[first], length, axis)
    a0, b0, length, axis = best
    along = np.char.mod("%.1f", a0 * size)
    across = np.char.mod("%.1f", (b0 + 0.5) * size)
    xs, ys = (along, across) if axis == 0 else (across, along)
    step = np.char.mod("%g", np.round(length * size, 3))
    seg = np.char.add(np.char.add(np.char.add(np.char.add("M", xs), " "), ys), "hv"[axis])
    d = "".join(np.char.add(seg, step).tolist())
    return d, int(a0.size)


# a polyline's vertices left out lie within this many px of the line drawn
POLYLINE_TOL_PX = 0.25


def _simplify(px, py, tol: float = POLYLINE_TOL_PX, max_passes: int = 64) -> np.ndarray:
    """Indices of the vertices of a polyline to draw: Douglas-Peucker run
    breadth first (each pass splits every segment at its farthest vertex,
    vectorised), with the first, last, lowest and highest vertices always
    kept; every vertex left out lies within ``tol`` px of the line drawn.
    All vertices when the passes run out."""
    n = px.size
    if n <= 3:
        return np.arange(n)
    keep = np.zeros(n, bool)
    keep[[0, n - 1, int(np.argmin(py)), int(np.argmax(py))]] = True
    j = np.arange(n)
    for _ in range(max_passes):
        k = np.flatnonzero(keep)
        seg = np.minimum(np.searchsorted(k, j, side="right") - 1, k.size - 2)
        a, b = k[seg], k[seg + 1]
        dx, dy = px[b] - px[a], py[b] - py[a]
        ll = dx * dx + dy * dy
        t = np.clip(((px - px[a]) * dx + (py - py[a]) * dy) / np.where(ll > 0, ll, 1.0), 0.0, 1.0)
        d = np.hypot(px - px[a] - t * dx, py - py[a] - t * dy)
        d[keep] = 0.0
        worst = np.maximum.reduceat(d, k[:-1])
        cand = np.flatnonzero((d > tol) & (d == worst[seg]))
        if not cand.size:
            return k
        first = cand[np.r_[True, seg[cand][1:] != seg[cand][:-1]]]
        keep[first] = True
    return j


def _polyline(px, py, colour, width=1.2, dash="", clip="") -> str:
    """A <polyline>, its vertices thinned to what shows (:func:`_simplify`:
    within ``POLYLINE_TOL_PX`` px, the extremes kept)."""
    px, py = np.asarray(px, float), np.asarray(py, float)
    ok = np.isfinite(px) & np.isfinite(py)
    if ok.sum() < 2:
        return ""
    px, py = px[ok], py[ok]
    keep = _simplify(px, py)
    pts = " ".join(np.char.add(np.char.add(np.char.mod("%.1f", px[keep]), ","),
                               np.char.mod("%.1f", py[keep])).tolist())
    da = f' stroke-dasharray="{dash}"' if dash else ""
    cp = f' clip-path="url(#{clip})"' if clip else ""
    return (f'<polyline points="{pts}" fill="none" stroke="{colour}" stroke-width="{width}"'
            f' stroke-linejoin="round"{da}{cp}/>')


def _decimation_note(stats, exact_max: int) -> str:
    """The <desc> of a figure whose heavy point layers went on the grid."""
    heavy = [(n, s) for n, s in stats if n > exact_max]
    if not heavy:
        return ""
    return (f"{sum(n for n, _ in heavy)} points in layers of more than {exact_max} drawn as "
            f"{sum(s for _, s in heavy)} runs of grid cells one marker wide: every point drawn, "
            "each within one marker width of its place")


def _svg(width, height, body: list[str], title: str, desc: str = "") -> str:
    return (f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {width} {height}" '
            f'width="{width}" height="{height}" class="fig" role="img">'
            f'<title>{escape(title)}</title>' + (f'<desc>{escape(desc)}</desc>' if desc else "") +
            '<style>.tick{font-family:sans-serif;font-size:10px;fill:#333}.lab{font-family:sans-serif;font-size:11px;fill:#111}'
            '.ann{font-family:sans-serif;font-size:11px;font-weight:bold}.leg{font-family:sans-serif;font-size:10px;fill:#222}</style>'
            + "".join(body) + "</svg>")


def _legend(ax, items) -> list[str]:
    """A one-row legend in the top margin, right-aligned above the plot."""
    out = []
    widths = [24 + 6.2 * len(label) for _, label, _ in items]
    x = ax.ml + ax.pw - sum(widths)
    y = ax.mt - 9
    for (colour, label, kind), w in zip(items, widths, strict=True):
        if kind == "line":
            out.append(f'<line x1="{x:.1f}" y1="{y}" x2="{x + 14:.1f}" y2="{y}" stroke="{colour}" '
                       'stroke-width="2"/>')
        else:
            out.append(f'<rect x="{x + 4:.1f}" y="{y - 3}" width="6" height="6" fill="{colour}"/>')
        out.append(f'<text x="{x + 18:.1f}" y="{y + 3.5}" class="leg">{escape(label)}</text>')
        x += w
    return out


def cross_section_svg(ld, lane_clearance_m: float, units: Units, *, sid, title: str = "",
                      width: int = 760, max_points: int = DOTS_EXACT_MAX) -> str:
    """The cross-section at one lane's minimum (paper Figure 10b).

    Parameters
    ----------
    ld : arcs.report.data.LaneDetail
        Cross-section points (offset from the left border, survey-frame z,
        class), road profile, lane boundaries and the minimum.
    lane_clearance_m : float
        The reported clearance (results.json), printed on the figure.
    units : Units
    sid : structure id (for unique SVG ids).
    max_points : a class with more points is drawn on a grid one marker
        wide (:func:`_dots_path`: every point drawn, within one marker of
        its place); the minimum and the lane boundaries are drawn exactly.

    Returns
    -------
    str
        An ``<svg>`` element; empty string when there are no cross-section points.
    """
    if ld.xs_offset_m is None or ld.xs_z_m is None or len(ld.xs_offset_m) == 0:
        return ""
    k = units.axis_scale
    off = ld.xs_offset_m
    z0 = ld.min_road_z_m
    if not math.isfinite(z0):
        # no explicit minimum: heights relative to the lowest road point
        road = ld.xs_cls == 1 if ld.xs_cls is not None else np.ones(off.size, bool)
        z0 = float(np.nanmin(ld.xs_z_m[road])) if road.any() else float(np.nanmin(ld.xs_z_m))
    h = ld.xs_z_m - z0
    cls = ld.xs_cls if ld.xs_cls is not None else np.zeros(off.size, np.uint8)
    ok = np.isfinite(off) & np.isfinite(h)
    x0, x1 = np.nanpercentile(off[ok], [0.5, 99.5])
    if ld.boundaries_m is not None and np.isfinite(ld.boundaries_m).any():
        # every lane boundary inside the figure (they may lie beyond the scanned road)
        x0 = min(x0, float(np.nanmin(ld.boundaries_m)) - 0.2)
        x1 = max(x1, float(np.nanmax(ld.boundaries_m)) + 0.2)
    y0, y1 = min(-0.3, float(np.nanmin(h[ok]))), float(np.nanpercentile(h[ok], 99.8))
    x0, x1 = k * (x0 - 0.3), k * (x1 + 0.3)
    y0, y1 = k * (y0 - 0.1), k * (y1 + 0.4)
    # equal scale; the height follows from the data aspect (bounded for layout)
    pw = width - 66
    ph = float(np.clip(pw * (y1 - y0) / (x1 - x0), 180, 420))
    ax = _Axes(x0, x1, y0, y1, width, int(ph + 64), equal=True)
    cid = f"xs{sid}_{ld.lane}"
    body = [f"<defs>{ax.clip(cid)}</defs>"]
    body += ax.frame(f"offset from left border ({units.axis_unit})",
                     f"height above road ({units.axis_unit})")
    stats = []
    for c in (0, 1, 2, 3):  # noise (4) is drawn faint after the rest
        m = (cls == c) & ok
        body.append(_dots_path(ax.X(k * off[m]), ax.Y(k * h[m]), 2.2 if c != 1 else 1.8,
                               CLASS_COLOURS[c], cid, exact_max=max_points, stats=stats))
    m = (cls == 4) & ok
    body.append(_dots_path(ax.X(k * off[m]), ax.Y(k * h[m]), 1.6, "#f4a0a0", cid,
                           exact_max=max_points, stats=stats))
    if ld.road_offset_m is not None and ld.road_z_m is not None:
        body.append(_polyline(ax.X(k * ld.road_offset_m), ax.Y(k * (ld.road_z_m - z0)),
                              "#333", 1.4, clip=cid))
    if ld.boundaries_m is not None:
        btop = ax.y1 - (ax.y1 - ax.y0) * 0.04
        for b in ld.boundaries_m[np.isfinite(ld.boundaries_m)]:
            bx = float(ax.X(k * b))
            body.append(f'<line x1="{bx:.1f}" y1="{float(ax.Y(0)):.1f}" x2="{bx:.1f}" '
                        f'y2="{float(ax.Y(btop)):.1f}" stroke="#e69f00" stroke-width="1" '
                        f'stroke-dasharray="5 4" clip-path="url(#{cid})"/>')
        mids = (ld.boundaries_m[:-1] + ld.boundaries_m[1:]) / 2   # NaN where a boundary is unknown
        for i, mx in enumerate(mids):
            if not math.isfinite(mx):
                continue
            colour = MIN_COLOUR if i + 1 == ld.lane else "#555"
            body.append(f'<text x="{float(ax.X(k * mx)):.1f}" y="{float(ax.Y(btop)) + 12:.1f}" '
                        f'class="ann" fill="{colour}" text-anchor="middle" clip-path="url(#{cid})">'
                        f'Lane {i + 1}</text>')
    if math.isfinite(ld.min_offset_m):
        mx = float(ax.X(k * ld.min_offset_m))
        top = ld.min_under_z_m - z0 if math.isfinite(ld.min_under_z_m) else lane_clearance_m
        top = top if math.isfinite(top) else 0.0
        ya, yb = float(ax.Y(0)), float(ax.Y(k * top))
        body.append(f'<line x1="{mx:.1f}" y1="{ya:.1f}" x2="{mx:.1f}" y2="{yb:.1f}" '
                    f'stroke="{MIN_COLOUR}" stroke-width="2"/>')
        body.append(f'<circle cx="{mx:.1f}" cy="{yb:.1f}" r="4" fill="none" stroke="{MIN_COLOUR}" '
                    'stroke-width="2"/>')
        anchor = "start" if mx < ax.ml + ax.pw * 0.7 else "end"
        dx = 7 if anchor == "start" else -7
        body.append(f'<text x="{mx + dx:.1f}" y="{(ya + yb) / 2:.1f}" class="ann" fill="{MIN_COLOUR}" '
                    f'text-anchor="{anchor}">{escape(units.height(lane_clearance_m))}</text>')
        body.append(f'<text x="{mx + dx:.1f}" y="{(ya + yb) / 2 + 13:.1f}" class="leg" '
                    f'text-anchor="{anchor}">at {escape(units.dist(ld.min_offset_m))} from left border'
                    '</text>')
    body += _legend(ax, [(CLASS_COLOURS[1], "road", "dot"),
                                            (CLASS_COLOURS[2], "overhead", "dot"),
                                            (CLASS_COLOURS[3], "lane marking", "dot"),
                                            (MIN_COLOUR, "minimum clearance", "line")])
    return _svg(ax.W, ax.H, body, title or f"Cross-section at the minimum of lane {ld.lane}",
                _decimation_note(stats, max_points))


def profile_svg(det, lane_results: list[dict], units: Units, *, sid, posted_m=None,
                signed_m=None, width: int = 760, height: int = 260, title: str = "") -> str:
    """Clearance along the structure, one line per lane.

    Parameters
    ----------
    det : arcs.report.data.StructureDetail
    lane_results : list of dict
        The structure's ``lanes`` entries of results.json (minimum marked).
    posted_m, signed_m : float, optional
        Posted clearance and the rule-set value, drawn as horizontal lines.

    Returns
    -------
    str
        ``<svg>``, or "" when no lane has a profile.
    """
    lanes = [ld for ld in det.lanes.values()
             if ld.profile_chainage_m is not None and ld.profile_clearance_m is not None
             and np.isfinite(ld.profile_clearance_m).any()]
    if not lanes:
        return ""
    k = units.axis_scale
    ch = np.concatenate([ld.profile_chainage_m for ld in lanes])
    cl = np.concatenate([ld.profile_clearance_m for ld in lanes])
    ok = np.isfinite(ch) & np.isfinite(cl)
    extra = [v for v in (posted_m, signed_m) if v is not None and math.isfinite(v)]
    lo = min([float(cl[ok].min())] + extra)
    hi = max([float(np.nanpercentile(cl[ok], 99))] + extra)
    pad = max(0.05, 0.1 * (hi - lo))
    ax = _Axes(k * ch[ok].min(), k * ch[ok].max(), k * (lo - pad), k * (hi + pad), width, height)
    cid = f"pr{sid}"
    body = [f"<defs>{ax.clip(cid)}</defs>"]
    body += ax.frame(f"chainage ({units.axis_unit})", f"clearance ({units.axis_unit})")
    legend = []
    for ld in lanes:
        colour = LANE_COLOURS[(ld.lane - 1) % len(LANE_COLOURS)]
        o = np.argsort(ld.profile_chainage_m)
        body.append(_polyline(ax.X(k * ld.profile_chainage_m[o]), ax.Y(k * ld.profile_clearance_m[o]),
                              colour, 1.4, clip=cid))
        legend.append((colour, f"lane {ld.lane}", "line"))
    if any(ld.fit_chainage_m is not None for ld in lanes):
        legend.append(("#777", "fitted underside − road", "dot"))
    for ld in lanes:
        if ld.fit_chainage_m is not None:
            colour = LANE_COLOURS[(ld.lane - 1) % len(LANE_COLOURS)]
            body.append(_dots_path(ax.X(k * ld.fit_chainage_m), ax.Y(k * ld.fit_clearance_m), 3.0,
                                   colour, cid))
    for lr in lane_results:
        try:
            lc, lv = float(lr.get("chainage_m")), float(lr.get("clearance_m"))
        except (TypeError, ValueError):
            continue
        if not (math.isfinite(lc) and math.isfinite(lv)):
            continue
        colour = LANE_COLOURS[(int(lr["lane"]) - 1) % len(LANE_COLOURS)]
        px, py = float(ax.X(k * lc)), float(ax.Y(k * lv))
        body.append(f'<circle cx="{px:.1f}" cy="{py:.1f}" r="4.5" fill="{MIN_COLOUR}" stroke="{colour}" '
                    'stroke-width="1.5"/>')
        body.append(f'<text x="{px + 7:.1f}" y="{py + 14:.1f}" class="ann" fill="{MIN_COLOUR}">'
                    f'L{int(lr["lane"])} {escape(units.height(lr["clearance_m"]))}</text>')
    for v, colour, label in ((posted_m, "#b00000", "posted"), (signed_m, "#6a3d9a", "rule value")):
        if v is not None and math.isfinite(v):
            py = float(ax.Y(k * v))
            body.append(f'<line x1="{ax.ml}" y1="{py:.1f}" x2="{ax.ml + ax.pw:.1f}" y2="{py:.1f}" '
                        f'stroke="{colour}" stroke-width="1.2" stroke-dasharray="7 4"/>')
            legend.append((colour, f"{label} {units.height(v)}", "line"))
    body += _legend(ax, legend)
    return _svg(ax.W, ax.H, body, title or "Clearance along the structure")


def _plan_frame(xy: np.ndarray):
    """Centre and principal direction of plan points (for a straightened view)."""
    c = np.nanmean(xy, axis=0)
    d = xy - c
    cov = np.cov(d[np.isfinite(d).all(axis=1)].T)
    w, v = np.linalg.eigh(cov)
    u = v[:, np.argmax(w)]
    return c, u


# height above the road -> colour, for overhead points in the plan view
_RAMP = ("#b2182b", "#ef8a62", "#fddbc7", "#d1e5f0", "#67a9cf", "#2166ac")


def _plan_coords(det):
    """Plan coordinates (along, across-up) in metres, plus labels, for either frame."""
    xyz = det.plan_xyz
    if det.frame == "road":
        # chainage to the right, offset from the left border downwards (the
        # left of the road is at the top, as seen driving left to right)
        return xyz[:, 0], -xyz[:, 1], "chainage", True, (0.0, np.array([1.0, 0.0]))
    c, u = _plan_frame(xyz[:, :2])
    nrm = np.array([-u[1], u[0]])
    return (xyz[:, :2] - c) @ u, (xyz[:, :2] - c) @ nrm, "along the structure, from its centre", False, (c, u)


def plan_svg(det, lane_results: list[dict], units: Units, *, sid, width: int = 760, height: int = 250,
             max_points: int = DOTS_EXACT_MAX, title: str = "") -> str:
    """Plan view of the structure: overhead points coloured by height above the road.

    In the road frame (``det.frame == "road"``) chainage runs left to right
    and the offset from the left border downwards; lane lines are drawn from
    ``det.lines_*``.  The across axis is exaggerated when the structure is
    long and narrow (the factor is printed).  Each lane's lowest point is
    marked with its lane number.  Every plan point is drawn; a colour with
    more than ``max_points`` points on a grid one marker wide
    (:func:`_dots_path`).
    """
    if det.plan_xyz is None or len(det.plan_xyz) == 0:
        return ""
    a_all, b_all, xname, flip, (c, u) = _plan_coords(det)
    h_all = det.plan_xyz[:, 2] if det.frame == "road" else None
    idx = np.arange(len(a_all))
    a, b = a_all, b_all
    k = units.axis_scale
    a0, a1 = float(np.nanmin(a_all)), float(np.nanmax(a_all))
    b0, b1 = float(np.nanmin(b_all)), float(np.nanmax(b_all))
    lines_c = lines_o = None
    if det.lines_offset_m is not None and det.frame == "road":
        w = (det.lines_chainage_m >= a0 - 5) & (det.lines_chainage_m <= a1 + 5)
        lines_c, lines_o = det.lines_chainage_m[w], det.lines_offset_m[w]
        a0 = min(a0, float(lines_c.min())) if lines_c.size else a0
        a1 = max(a1, float(lines_c.max())) if lines_c.size else a1
        lo = lines_o[np.isfinite(lines_o)]
        if lo.size:
            b0, b1 = min(b0, -float(lo.max())), max(b1, -float(lo.min()))
    pw, ph = width - 66, height - 64
    span_a, span_b = max(a1 - a0, 1e-3), max(b1 - b0, 1e-3)
    exag = 1.0
    if span_b * pw / span_a < ph * 0.6:  # narrow: exaggerate across to fill ~60 % of the height
        exag = float(max(1, round((ph * 0.6) / (span_b * pw / span_a))))
    else:  # wide (a bridge over a wide road): a taller figure at 1:1
        height = int(np.clip(span_b * pw / span_a * 1.1, ph, 460)) + 64
    ax = _Axes(k * a0, k * a1, k * (b0 - 0.3) * exag, k * (b1 + 0.3) * exag, width, height, equal=True)
    cid = f"pl{sid}"
    body = [f"<defs>{ax.clip(cid)}</defs>"]
    ylab = (f"offset from left border ({units.axis_unit})" if flip else f"across ({units.axis_unit})")
    if exag > 1:
        ylab += f", ×{exag:g}"
    body += ax.frame(f"{xname} ({units.axis_unit})", ylab, yscale=1.0 / exag, yflip=flip)
    legend, stats = [], []
    if h_all is not None and np.isfinite(h_all).any():
        lo_h = float(np.nanmin(h_all))
        edges = lo_h + np.array([0.05, 0.15, 0.3, 0.6, 1.0])
        bins = np.digitize(det.plan_xyz[idx, 2], edges)
        for j in range(len(_RAMP)):
            m = bins == j
            body.append(_dots_path(ax.X(k * a[m]), ax.Y(k * b[m] * exag), 2.0, _RAMP[j], cid,
                                   exact_max=max_points, stats=stats))
        legend += [(_RAMP[0], f"< {units.height(lo_h + 0.05)}", "dot"),
                   (_RAMP[2], f"< {units.height(lo_h + 0.3)}", "dot"),
                   (_RAMP[5], f"≥ {units.height(lo_h + 1.0)}", "dot")]
    else:
        for cc in (1, 0, 3, 2):
            m = det.plan_cls[idx] == cc
            body.append(_dots_path(ax.X(k * a[m]), ax.Y(k * b[m] * exag), 1.6, CLASS_COLOURS[cc], cid,
                                   exact_max=max_points, stats=stats))
        legend += [(CLASS_COLOURS[1], "road", "dot"), (CLASS_COLOURS[2], "overhead", "dot")]
    if lines_c is not None and lines_c.size:
        for j in range(lines_o.shape[1]):
            body.append(_polyline(ax.X(k * lines_c), ax.Y(-k * lines_o[:, j] * exag),
                                  "#e69f00", 1.2, dash="6 4", clip=cid))
        legend.append(("#e69f00", "lane lines", "line"))
    if det.low_xyz is not None and len(det.low_xyz):
        if det.frame == "road":
            la, lb = det.low_xyz[:, 0], -det.low_xyz[:, 1]
        else:
            nrm = np.array([-u[1], u[0]])
            la, lb = (det.low_xyz[:, :2] - c) @ u, (det.low_xyz[:, :2] - c) @ nrm
        for lane, xa, xb in zip(det.low_lanes, la, lb, strict=False):
            px, py = float(ax.X(k * xa)), float(ax.Y(k * xb * exag))
            body.append(f'<path d="M{px - 6:.1f} {py - 6:.1f}L{px + 6:.1f} {py + 6:.1f}M{px - 6:.1f} '
                        f'{py + 6:.1f}L{px + 6:.1f} {py - 6:.1f}" stroke="#000" stroke-width="2.6"/>')
            body.append(f'<text x="{px + 8:.1f}" y="{py - 6:.1f}" class="ann" fill="#000">L{lane}</text>')
        legend.append(("#000", "lane minimum", "line"))
    body += _legend(ax, legend)
    return _svg(ax.W, ax.H, body, title or "Plan view", _decimation_note(stats, max_points))


def _points3d(det, max_points: int):
    """Points for the 3D views in a local metric frame (x along, y left, z up).

    Returns (xyz (N, 3) float, cls (N,) uint8, lows [(top, foot)], centre) or
    None.  In the road frame the road is z = 0 and lane lines are added as
    marking points (cls 3) so the underside is seen over its lanes.
    """
    if det.plan_xyz is None or len(det.plan_xyz) == 0 or not np.isfinite(det.plan_xyz[:, 2]).any():
        return None
    xyz = det.plan_xyz
    ok = np.isfinite(xyz).all(axis=1)
    xyz, cls = xyz[ok], det.plan_cls[ok]
    if len(xyz) > max_points:
        sel = np.sort(np.random.default_rng(2).choice(len(xyz), max_points, replace=False))
        xyz, cls = xyz[sel], cls[sel]
    if det.frame == "road":
        pts = np.column_stack([xyz[:, 0], -xyz[:, 1], xyz[:, 2]])
        extra = []
        if det.lines_offset_m is not None:
            # lane lines every 0.25 m along (interpolated), at road level
            s_lo, s_hi = float(pts[:, 0].min()), float(pts[:, 0].max())
            ss = np.arange(s_lo, s_hi, 0.25)
            for j in range(det.lines_offset_m.shape[1]):
                col = det.lines_offset_m[:, j]
                good = np.isfinite(col)
                if good.sum() >= 2:
                    oo = np.interp(ss, det.lines_chainage_m[good], col[good])
                    extra.append(np.column_stack([ss, -oo, np.zeros_like(ss)]))
        if extra:
            e = np.concatenate(extra)
            pts = np.concatenate([pts, e])
            cls = np.concatenate([cls, np.full(len(e), 3, np.uint8)])
        lows = []
        if det.low_xyz is not None:
            for sch, off, clr in det.low_xyz:
                lows.append((np.array([sch, -off, clr]), np.array([sch, -off, 0.0])))
    else:
        pts = xyz
        lows = [(p, p - np.array([0, 0, 4.0])) for p in (det.low_xyz if det.low_xyz is not None else [])]
    c = pts.mean(axis=0)
    return pts - c, cls, [(t - c, f - c) for t, f in lows], c


def _colour_index(det, rel, cls, c):
    """Palette index per point (into CLASS_COLOURS + _RAMP) and the ramp edges.

    Class colour, except overhead points in the road frame, which get the
    plan view's height-above-road ramp (5 + bin; edges 5, 15, 30, 60, 100 cm
    above the lowest point).
    """
    col = cls.astype(np.uint8).copy()
    edges = None
    if det.frame == "road":
        h = rel[:, 2] + c[2]
        over = (cls == 2) & np.isfinite(h)
        if over.any():
            edges = float(np.min(h[over])) + np.array([0.05, 0.15, 0.3, 0.6, 1.0])
            col[over] = 5 + np.digitize(h[over], edges)
    return col, edges


def viewer_payload(det, lane_results: list[dict], units: Units, *, max_points: int = 40000) -> str | None:
    """JSON for the inline 3D viewer (``arcs/report/templates/viewer.js``), or None.

    Points (local frame of :func:`_points3d`, metres) are sent as
    little-endian float32 and uint8 class codes, base64 encoded; each lane
    minimum as its top (underside) and foot (road) point with a label.  The
    string is safe inside ``<script>``.
    """
    got = _points3d(det, max_points)
    if got is None:
        return None
    rel, cls, lows, c = got
    col, edges = _colour_index(det, rel, cls, c)
    legend = ([f"< {units.height(e)}" for e in edges] + [f"≥ {units.height(edges[-1])}"]
              if edges is not None else [])
    clr = {int(lr["lane"]): lr.get("clearance_m", math.nan) for lr in lane_results}
    lab = []
    for i, (top, foot) in enumerate(lows):
        lane = det.low_lanes[i] if i < len(det.low_lanes) else i + 1
        lab.append({"p": [float(v) for v in top], "q": [float(v) for v in foot],
                    "label": f"L{lane} {units.height(clr.get(lane, math.nan))}"})
    doc = {"n": int(len(rel)), "xyz": base64.b64encode(rel.astype("<f4").tobytes()).decode("ascii"),
           "cls": base64.b64encode(cls.astype(np.uint8).tobytes()).decode("ascii"),
           "col": base64.b64encode(col.tobytes()).decode("ascii"),
           "colours": list(CLASS_COLOURS) + list(_RAMP), "names": list(CLASS_NAMES),
           "ramp": legend, "lows": lab}
    return json.dumps(doc).replace("</", "<\\/")


def render_3d_png(det, *, size=(1400, 800)) -> bytes | None:
    """Off-screen pyvista render of the structure's points (for print), PNG bytes.

    Uses VTK's off-screen path (OSMesa/EGL; no display needed).  Returns None
    when there are no 3D points or off-screen rendering is unavailable.
    """
    got = _points3d(det, 200000)
    if got is None:
        return None
    try:
        import pyvista as pv
        from vtkmodules.vtkCommonCore import vtkLogger
    except ImportError:  # pragma: no cover - pyvista is a dependency
        return None
    # VTK tries X first and logs "bad X server connection" before falling
    # back to off-screen (OSMesa/EGL) rendering: keep that off the user's terminal
    vtkLogger.SetStderrVerbosity(vtkLogger.VERBOSITY_ERROR)
    pv.OFF_SCREEN = True
    rel, cls, lows, centre = got
    xyz, c = rel, np.zeros(3)
    col, _ = _colour_index(det, rel, cls, centre)
    rgb = np.array([[int(h[i:i + 2], 16) for i in (1, 3, 5)] for h in CLASS_COLOURS + _RAMP], np.uint8)
    try:
        pl = pv.Plotter(off_screen=True, window_size=list(size))
        # one sample per pixel: at 1400 px over the text width (about 200
        # dpi printed) multisampling changes little, and VTK's software
        # renderer spent 2/3 of the render on it (0.11 -> 0.04 s CPU each)
        ren_win = getattr(pl, "ren_win", None)
        if ren_win is not None:
            ren_win.SetMultiSamples(1)
        pl.set_background("white")
        cloud = pv.PolyData(xyz - c)
        cloud["rgb"] = rgb[np.clip(col, 0, len(rgb) - 1)]
        pl.add_points(cloud, scalars="rgb", rgb=True, point_size=3.0)
        span = float(np.ptp(xyz, axis=0).max())
        for top, foot in lows:
            pl.add_mesh(pv.Sphere(radius=max(0.12, span * 0.004), center=top), color="#d00000")
            pl.add_mesh(pv.Line(foot, top), color="#d00000", line_width=3)
        u = np.array([1.0, 0.0]) if det.frame == "road" else _plan_frame(xyz[:, :2])[1]
        u3, v3 = np.array([u[0], u[1], 0.0]), np.array([-u[1], u[0], 0.0])
        rel = xyz - c
        along, across = rel[:, :2] @ u, rel[:, :2] @ v3[:2]
        ext_a, ext_c = float(np.ptp(along)), float(np.ptp(across))
        z_lo, z_hi = np.percentile(rel[:, 2], [2, 98])
        if ext_a > 3 * ext_c:
            # long (a tunnel): look into it from just before one end, like a driver
            eye = (along.min() - 0.5 * ext_c) * u3 + np.array([0, 0, z_lo + 0.55 * (z_hi - z_lo)])
            focal = (along.min() + 0.5 * ext_a) * u3 + np.array([0, 0, z_lo + 0.45 * (z_hi - z_lo)])
            pl.camera_position = [tuple(eye), tuple(focal), (0.0, 0.0, 1.0)]
            pl.camera.view_angle = 50.0
        else:
            # compact (a bridge, a barrier): oblique view from beside and ahead, z up
            d = 1.6 * max(ext_a, ext_c, 8.0)
            eye = -0.5 * d * u3 - 0.8 * d * v3 + np.array([0, 0, 0.45 * d])
            pl.camera_position = [tuple(eye), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)]
            pl.reset_camera()
            pl.camera.zoom(1.2)
        img = pl.screenshot(None, return_img=True)
        pl.close()
    except Exception as err:  # VTK raises plain RuntimeError without a GL context
        log.warning("3D render unavailable (%s); the printed report has no 3D view", err)
        return None
    import io
    import struct
    import zlib

    # encode PNG without extra dependencies (pyvista's writer needs a path)
    h, w = img.shape[:2]
    rows = np.ascontiguousarray(img[:, :, :3], dtype=np.uint8).reshape(h, -1)
    raw = np.concatenate([np.zeros((h, 1), np.uint8), rows], axis=1).tobytes()  # filter 0 per row

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))
    buf = io.BytesIO()
    buf.write(b"\x89PNG\r\n\x1a\n")
    buf.write(chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)))
    buf.write(chunk(b"IDAT", zlib.compress(raw, 6)))
    buf.write(chunk(b"IEND", b""))
    return buf.getvalue()
